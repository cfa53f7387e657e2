//! The synthetic experiment (placeholder).
