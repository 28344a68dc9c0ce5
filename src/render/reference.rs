//! CPU float64 reference renderer (tests and finite differences).
