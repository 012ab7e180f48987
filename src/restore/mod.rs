//! Restorations.
