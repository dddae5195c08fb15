//! What a person reads: `BENCHMARKS.md` ([`benchmarks`]), `RESULTS.md`
//! ([`results`]) and training curves ([`plot`]).

pub mod benchmarks;
pub mod plot;
pub mod results;
