//! Evaluation against ground truth: [`metrics`] (RMSE, NEES, coverage) and [`report`]
//! (SVG figures and Markdown tables).

pub mod metrics;
pub mod report;
