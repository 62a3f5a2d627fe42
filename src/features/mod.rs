//! The route processor (paper module 2): Valhalla responses → features on a
//! 1 m grid, with a content-keyed Parquet cache.

pub mod cache;
pub mod geometry;
pub mod grade;
pub mod grid;
pub mod stitch;
