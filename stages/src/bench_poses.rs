//! `d2rf bench poses` (placeholder while being written).
