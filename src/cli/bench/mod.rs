//! `tetherloc bench TARGET`: every benchmark prints ratios against a baseline measured
//! in the same run.

pub mod catenary;
pub mod daemon;
