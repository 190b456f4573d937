//! `bilat-dash`: Rerun dashboards for Bi-LAT.
fn main() {}
