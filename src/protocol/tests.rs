//! Tests of the shipped charts, cell by cell.
