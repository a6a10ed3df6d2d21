//! Window validation tests.
