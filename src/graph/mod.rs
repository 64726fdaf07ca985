//! Placeholder for the `graph` stage; its issue fills it in.
