//! The one shared test helper module (`mod common;` in each test file): the GPU, error
//! metrics, fixture locations and the skip rule. Submodules: [`nn`] (f64 CPU reference ops,
//! finite differences, the op checker), [`nets`] (network fixtures and their generated
//! weights), [`splat`] (gsplat fixtures, random scenes).
//!
//! Fixtures come from two places. The committed ones under `tests/fixtures` are always
//! required: [`fixture`] panics when one is missing. The shared ones (`$GSD_DATA`, default
//! `../shared/data`; `$GSD_REFERENCE`, default `../shared/reference`, both next to the crate)
//! are optional: [`present`] skips a test without them, unless `GSD_REQUIRE_FIXTURES=1`, which
//! turns the skip into a failure naming the missing path.
#![allow(dead_code)] // each test binary uses a different subset

pub mod nets;
pub mod nn;
pub mod splat;

use gsd::gpu::Gpu;
use gsd::nn::Ctx;
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};

/// One adapter per test binary, shared by its tests (opening one per test is slow on
/// lavapipe and holds a device each).
pub fn gpu() -> Arc<Gpu> {
    static GPU: OnceLock<Arc<Gpu>> = OnceLock::new();
    GPU.get_or_init(|| {
        Arc::new(Gpu::new(None).expect(
            "a wgpu adapter (install mesa-vulkan-drivers for lavapipe, or set GSD_ADAPTER)",
        ))
    })
    .clone()
}

/// A handle of its own on the shared device, for tests that change its limits
/// (e.g. a smaller `max_storage_binding` to force chunking).
pub fn own_gpu() -> Gpu {
    gpu().share()
}

/// An nn context (its own buffer pool) on the shared device.
pub fn ctx() -> Ctx {
    Ctx::new(gpu())
}

/// ‖a − b‖₂ / ‖b‖₂ in f64 (b is the reference); 0 when both are zero.
pub fn rel_err<A: Copy + Into<f64>, B: Copy + Into<f64>>(a: &[A], b: &[B]) -> f64 {
    assert_eq!(a.len(), b.len(), "rel_err: lengths differ");
    let (mut num, mut den) = (0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        let (x, y): (f64, f64) = (x.into(), y.into());
        num += (x - y) * (x - y);
        den += y * y;
    }
    if den == 0.0 {
        if num == 0.0 {
            0.0
        } else {
            f64::INFINITY
        }
    } else {
        (num / den).sqrt()
    }
}

/// max |a − b| / max |b| (b is the reference); the absolute error when b is all (near) zero.
pub fn max_rel_err<A: Copy + Into<f64>, B: Copy + Into<f64>>(a: &[A], b: &[B]) -> f64 {
    let err = max_abs_diff(a, b);
    let scale = b.iter().fold(0f64, |m, &y| m.max(y.into().abs()));
    if scale < 1e-20 {
        err
    } else {
        err / scale
    }
}

/// max |a − b| in f64.
pub fn max_abs_diff<A: Copy + Into<f64>, B: Copy + Into<f64>>(a: &[A], b: &[B]) -> f64 {
    assert_eq!(a.len(), b.len(), "max_abs_diff: lengths differ");
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x.into() - y.into()).abs())
        .fold(0.0, f64::max)
}

pub fn to_f64(v: &[f32]) -> Vec<f64> {
    v.iter().map(|&x| x as f64).collect()
}

/// The crate root.
pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A committed fixture, `tests/fixtures/{rel}`: it must exist (a clean clone has it), so a
/// missing one fails the test with its path.
pub fn fixture(rel: &str) -> PathBuf {
    let p = repo().join("tests/fixtures").join(rel);
    assert!(
        p.exists(),
        "committed fixture {} is missing: restore it (git checkout tests/fixtures) or \
         regenerate it with its script in scripts/",
        p.display()
    );
    p
}

/// `$GSD_DATA`, else `../shared/data` next to the crate (not checked).
pub fn data_root() -> PathBuf {
    shared_root("GSD_DATA", "../shared/data")
}

/// `$GSD_REFERENCE`, else `../shared/reference` next to the crate (not checked).
pub fn reference_root() -> PathBuf {
    shared_root("GSD_REFERENCE", "../shared/reference")
}

fn shared_root(var: &str, default: &str) -> PathBuf {
    match std::env::var_os(var) {
        Some(d) => PathBuf::from(d),
        None => repo().join(default),
    }
}

/// `{data_root}/{rel}` if it exists; else None after a skip note (or a panic under
/// `GSD_REQUIRE_FIXTURES=1`, see [`present`]).
pub fn data(rel: &str) -> Option<PathBuf> {
    let p = data_root().join(rel);
    present(&[&p]).then_some(p)
}

/// `{reference_root}/{rel}` if it exists; else as [`data`].
pub fn reference(rel: &str) -> Option<PathBuf> {
    let p = reference_root().join(rel);
    present(&[&p]).then_some(p)
}

/// The skip rule for optional (shared) fixtures: true when every path exists. Otherwise a
/// "skipping" note naming the first missing one and false, or, with `GSD_REQUIRE_FIXTURES=1`
/// (set by .ci/run where ../shared exists), a panic naming it.
pub fn present(paths: &[&Path]) -> bool {
    let Some(missing) = paths.iter().find(|p| !p.exists()) else {
        return true;
    };
    if require_fixtures() {
        panic!(
            "fixture {} not found and GSD_REQUIRE_FIXTURES=1 (set GSD_DATA / GSD_REFERENCE \
             to the shared folders)",
            missing.display()
        );
    }
    eprintln!(
        "skipping: fixture {} not found (set GSD_DATA / GSD_REFERENCE; \
         GSD_REQUIRE_FIXTURES=1 makes this a failure)",
        missing.display()
    );
    false
}

fn require_fixtures() -> bool {
    std::env::var("GSD_REQUIRE_FIXTURES").is_ok_and(|v| v == "1")
}
