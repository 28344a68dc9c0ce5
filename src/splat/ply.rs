//! INRIA 3DGS PLY import/export.
