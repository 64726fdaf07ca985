//! SQLite store and blobs.
