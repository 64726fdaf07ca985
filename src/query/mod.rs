//! Placeholder for the `query` stage; its issue fills it in.
