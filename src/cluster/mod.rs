//! Placeholder for the `cluster` stage; its issue fills it in.
pub mod features;
