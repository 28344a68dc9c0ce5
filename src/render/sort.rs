//! GPU radix sort and prefix sum.
