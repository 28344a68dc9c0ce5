//! The network parity tests' fixtures: io files, relative-error reports, the generated
//! weights of the fixture specs.

use super::{max_rel_err, rel_err};
use gsd::nets::weights::{HostTensor, Weights};
use gsd::nn::{Ctx, Tensor};
use std::path::PathBuf;

/// `tests/fixtures/nn/{path}` (committed: must exist).
pub fn nn_fixture(path: &str) -> PathBuf {
    super::fixture(&format!("nn/{path}"))
}

/// The tensors of one io file.
pub struct Io(pub Weights);

impl Io {
    pub fn load(path: &str) -> Io {
        Io(Weights::from_file(&nn_fixture(path)).unwrap())
    }

    pub fn host(&self, name: &str) -> &HostTensor {
        self.0
            .get(name)
            .unwrap_or_else(|| panic!("{}: no tensor {name}", self.0.source))
    }

    pub fn upload(&self, ctx: &Ctx, name: &str) -> Tensor {
        let t = self.host(name);
        ctx.from_slice(&t.data, &t.shape).unwrap()
    }
}

/// Compares a GPU tensor with a fixture tensor (shape and relative error).
pub fn compare(ctx: &Ctx, what: &str, t: &Tensor, want: &HostTensor) -> f64 {
    assert_eq!(t.shape(), want.shape.as_slice(), "{what}: shape");
    let got = ctx.to_vec(t);
    let e = rel_err(&got, &want.data);
    eprintln!(
        "{what}: rel err {e:.2e} (max abs err / absmax {:.2e})",
        max_rel_err(&got, &want.data)
    );
    e
}

/// The fixtures' trunk generator (tests/fixtures/nn/README.md): FNV-1a 64 of the key seeds
/// splitmix64; values uniform in [-bound, bound).
pub fn fnv1a64(s: &str) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in s.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

pub fn splitmix_uniform(key: &str, numel: usize, bound: f32) -> Vec<f32> {
    let mut state = fnv1a64(key);
    (0..numel)
        .map(|_| {
            state = state.wrapping_add(0x9E3779B97F4A7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
            z ^= z >> 31;
            let u = (z >> 40) as f32 / 16777216.0;
            (2.0 * u - 1.0) * bound
        })
        .collect()
}

/// model.safetensors plus the generated trunk of fixture `name`.
pub fn lpips_fixture_weights(name: &str) -> Weights {
    let mut w = Weights::from_file(&nn_fixture(&format!("{name}/model.safetensors"))).unwrap();
    let cfg: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(nn_fixture(&format!("{name}/config.json"))).unwrap(),
    )
    .unwrap();
    let tensors = cfg["trunk"]["tensors"].as_object().unwrap();
    for (key, spec) in tensors {
        let shape: Vec<usize> = spec["shape"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect();
        let bound = spec["bound"].as_f64().unwrap() as f32;
        let n = shape.iter().product();
        w.insert(key, &shape, splitmix_uniform(key, n, bound))
            .unwrap();
    }
    w
}

/// The keys and shapes of a fixture weight spec (`weights.json`: key → {shape, bound,
/// offset}), as the SVD fixture scripts write it.
pub fn spec_entries(spec_file: &std::path::Path) -> Vec<(String, Vec<usize>, f32, f32)> {
    let text = std::fs::read_to_string(spec_file)
        .unwrap_or_else(|e| panic!("{}: {e}", spec_file.display()));
    let spec: std::collections::BTreeMap<String, serde_json::Value> =
        serde_json::from_str(&text).unwrap();
    spec.into_iter()
        .map(|(key, s)| {
            let shape = s["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            let bound = s["bound"].as_f64().unwrap_or(0.0) as f32;
            let offset = s["offset"].as_f64().unwrap_or(0.0) as f32;
            (key, shape, bound, offset)
        })
        .collect()
}

/// The weights a fixture spec describes: offset + the splitmix trunk generator's values
/// (what the fixture scripts loaded into the PyTorch model), optionally rounded to f16.
pub fn generated_weights(spec_file: &std::path::Path, f16: bool) -> Weights {
    let mut w = Weights::new(&spec_file.display().to_string());
    for (key, shape, bound, offset) in spec_entries(spec_file) {
        let v = splitmix_uniform(&key, shape.iter().product(), bound)
            .into_iter()
            .map(|x| x + offset)
            .map(|x| {
                if f16 {
                    half::f16::from_f32(x).to_f32()
                } else {
                    x
                }
            })
            .collect();
        w.insert(&key, &shape, v).unwrap();
    }
    w
}
