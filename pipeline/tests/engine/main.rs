//! The engine's contract, tested with small pure-Rust stages (no Python): cache hits, misses with
//! their reasons, reverts, crashes, locks, single-stage reruns and failure isolation.
//!
//! `fixture` holds the stages and the workspace they run in; each other module one part of the
//! contract.

mod damage;
mod failures;
mod fixture;
mod freshness;
mod gc;
mod plan;
mod python_keys;
mod writers;
