//! EdgeSentry inspection engine: scan-vs-BIM computation.
//!
//! This crate is pure computation. It reads the files or readers it is given and nothing
//! else: no network, no database, no clock. The first brick is [`scan`], streaming readers
//! for PLY, PCD and XYZ point clouds.
#![forbid(unsafe_code)]

pub mod scan;
