//! What a person reads: `BENCHMARKS.md` ([`benchmarks`]), `RESULTS.md`
//! ([`results`]), a seed study's report ([`seeds`]), training curves
//! ([`plot`]) and a run's page ([`run_page`]).

pub mod benchmarks;
pub mod evaluation;
pub mod plot;
pub mod results;
pub mod run_page;
pub mod seeds;
