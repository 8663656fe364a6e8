pub fn placeholder() {}
pub mod depth;
pub mod flow;
pub mod masks;
pub mod bench_priors;
