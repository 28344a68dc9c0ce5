//! Named weights on the host and a path-prefixed loader that uploads them to a [`Ctx`],
//! collecting every missing, unexpected and mis-shaped key into one error.

use crate::nn::{Ctx, Tensor};
use anyhow::{bail, Context, Result};
use std::borrow::Cow;
use std::cell::RefCell;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::Path;
use std::sync::{Arc, Mutex};

/// A weight's key and shape.
pub type KeyShape = (String, Vec<usize>);

/// One stored tensor, widened to f32; `dtype` is the stored type as written in the file.
#[derive(Debug, Clone)]
pub struct HostTensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
    pub dtype: String,
}

/// Weights by name, and where they came from (for messages).
#[derive(Debug, Clone, Default)]
pub struct Weights {
    pub tensors: BTreeMap<String, HostTensor>,
    pub source: String,
    /// Upload matrices and kernels (rank ≥ 2) as f16 where the adapter can: half the device
    /// memory (the 1.5B-parameter SVD UNet needs it), ~1e-3 relative error. Norm parameters
    /// and biases stay f32. Off by default: the parity tests compare f32 weights.
    pub f16: bool,
    /// Seeded random values stand in for every key a model asks for and these weights lack
    /// ([`Weights::random`]): real-size networks for benchmarks, tiny ones without files.
    pub random: Option<u64>,
    /// Nothing is stored or uploaded: the loader only records the keys and shapes a model
    /// asks for ([`Weights::requested`]) and hands out 1-element placeholders, so a
    /// full-size model's key set can be checked without its gigabytes ([`Weights::shapes_only`]).
    pub shapes_only: bool,
    /// Where loaders record every (key, shape) requested from these weights, shared by
    /// clones (model constructors clone their weights), read with [`Weights::requested`].
    pub requests: Arc<Mutex<Vec<KeyShape>>>,
}

impl Weights {
    pub fn new(source: &str) -> Weights {
        Weights {
            tensors: BTreeMap::new(),
            source: source.to_string(),
            f16: false,
            random: None,
            shapes_only: false,
            requests: Arc::default(),
        }
    }

    /// No stored tensors: every weight a model asks for is drawn from `seed` and its key
    /// (uniform with variance 1/fan_in for matrices and kernels, so activations keep their
    /// scale through deep stacks; 1-D `weight`s (norm scales) 1, other 1-D tensors 0.1·U).
    pub fn random(seed: u64) -> Weights {
        Weights {
            random: Some(seed),
            ..Weights::new(&format!("random weights (seed {seed})"))
        }
    }

    /// No weights at all: models built from these record what they request
    /// ([`Weights::requested`]) and get 1-element placeholder tensors, which must not be
    /// used for compute (model constructors therefore do no arithmetic on weights).
    pub fn shapes_only() -> Weights {
        Weights {
            shapes_only: true,
            ..Weights::new("shapes only (no weights)")
        }
    }

    /// Every (key, shape) that loaders asked these weights (or a clone of them) for, in
    /// request order, repeats included.
    pub fn requested(&self) -> Vec<KeyShape> {
        self.requests.lock().expect("not poisoned").clone()
    }

    /// These weights, uploaded as f16 by every model constructor when `on` ([`Weights::f16`]).
    pub fn with_f16(mut self, on: bool) -> Weights {
        self.f16 = on;
        self
    }

    /// Every tensor of a safetensors file.
    pub fn from_file(path: &Path) -> Result<Weights> {
        let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
        Weights::from_bytes(&bytes, &path.display().to_string())
    }

    pub fn from_bytes(bytes: &[u8], source: &str) -> Result<Weights> {
        let st = safetensors::SafeTensors::deserialize(bytes)
            .with_context(|| format!("{source}: not a safetensors file"))?;
        let mut w = Weights::new(source);
        for (name, view) in st.tensors() {
            let data = crate::nn::safetensors::to_f32(&view)
                .with_context(|| format!("{source}: tensor {name}"))?;
            let dtype = format!("{:?}", view.dtype());
            w.tensors.insert(
                name,
                HostTensor {
                    shape: view.shape().to_vec(),
                    data,
                    dtype,
                },
            );
        }
        Ok(w)
    }

    /// Adds the tensors of `other` (a shard or a separately generated part).
    pub fn extend(&mut self, other: Weights) {
        self.tensors.extend(other.tensors);
    }

    pub fn insert(&mut self, key: &str, shape: &[usize], data: Vec<f32>) -> Result<()> {
        anyhow::ensure!(
            data.len() == shape.iter().product::<usize>(),
            "{key}: {} values for shape {shape:?}",
            data.len()
        );
        self.tensors.insert(
            key.to_string(),
            HostTensor {
                shape: shape.to_vec(),
                data,
                dtype: "F32".into(),
            },
        );
        Ok(())
    }

    /// Renames `PREFIX.key` to `key` when every key that matters carries the prefix (e.g.
    /// `vit.` in a ViTForImageClassification save); keys without it are left alone.
    pub fn strip_prefix(&mut self, prefix: &str) {
        if !self.tensors.keys().any(|k| k.starts_with(prefix)) {
            return;
        }
        let old = std::mem::take(&mut self.tensors);
        for (k, v) in old {
            let k = k.strip_prefix(prefix).map(str::to_string).unwrap_or(k);
            self.tensors.insert(k, v);
        }
    }

    pub fn get(&self, key: &str) -> Option<&HostTensor> {
        self.tensors.get(key)
    }

    pub fn num_params(&self) -> usize {
        self.tensors.values().map(|t| t.data.len()).sum()
    }

    /// Stored dtypes and how many tensors have each.
    pub fn dtypes(&self) -> BTreeMap<String, usize> {
        let mut m = BTreeMap::new();
        for t in self.tensors.values() {
            *m.entry(t.dtype.clone()).or_insert(0) += 1;
        }
        m
    }
}

/// Uploads weights by key and remembers what did not fit; [`Loader::finish`] reports it.
pub struct Loader<'a> {
    ctx: &'a Ctx,
    weights: &'a Weights,
    f16: bool,
    used: RefCell<BTreeSet<String>>,
    missing: RefCell<Vec<String>>,
    misshaped: RefCell<Vec<String>>,
}

impl<'a> Loader<'a> {
    /// f16 storage as [`Weights::f16`] asks (default f32); see [`Loader::f16`].
    pub fn new(ctx: &'a Ctx, weights: &'a Weights) -> Loader<'a> {
        Loader {
            ctx,
            weights,
            f16: weights.f16,
            used: RefCell::default(),
            missing: RefCell::default(),
            misshaped: RefCell::default(),
        }
    }

    /// Store rank ≥ 2 weights as f16 where the adapter can ([`Ctx::weight`]): half the memory
    /// and bandwidth, ~1e-3 relative error.
    pub fn f16(mut self, on: bool) -> Self {
        self.f16 = on;
        self
    }

    pub fn ctx(&self) -> &'a Ctx {
        self.ctx
    }

    /// The root path.
    pub fn root(&self) -> Vb<'_> {
        Vb {
            loader: self,
            prefix: String::new(),
        }
    }

    /// Host values of `key` if present with `shape` (or drawn, for [`Weights::random`]);
    /// problems are recorded, not returned.
    pub fn host(&self, key: &str, shape: &[usize]) -> Option<Cow<'a, HostTensor>> {
        self.weights
            .requests
            .lock()
            .expect("not poisoned")
            .push((key.to_string(), shape.to_vec()));
        if self.weights.shapes_only {
            return None;
        }
        let Some(t) = self.weights.get(key) else {
            if let Some(seed) = self.weights.random {
                return Some(Cow::Owned(random_tensor(seed, key, shape)));
            }
            self.missing.borrow_mut().push(format!("{key} {shape:?}"));
            return None;
        };
        self.used.borrow_mut().insert(key.to_string());
        if t.shape != shape {
            self.misshaped
                .borrow_mut()
                .push(format!("{key} (file {:?}, expected {shape:?})", t.shape));
            return None;
        }
        Some(Cow::Borrowed(t))
    }

    /// Marks `key` as known but unused (it is not reported as unexpected).
    pub fn skip(&self, key: &str) {
        if self.weights.get(key).is_some() {
            self.used.borrow_mut().insert(key.to_string());
        }
    }

    /// Uploads `key`; a zero placeholder stands in when it is missing or mis-shaped (a
    /// 1-element one for [`Weights::shapes_only`]).
    pub fn tensor(&self, key: &str, shape: &[usize]) -> Result<Tensor> {
        if self.weights.shapes_only {
            self.host(key, shape);
            return self.ctx.zeros(&[1]);
        }
        match self.host(key, shape) {
            Some(t) if self.f16 && shape.len() >= 2 => self.ctx.weight(&t.data, shape),
            Some(t) => self.ctx.from_slice(&t.data, shape),
            None => self.ctx.zeros(shape),
        }
    }

    /// Uploads `f(values of key)` (a load-time transform of a constant weight, e.g. BiT's
    /// weight standardisation); a zero placeholder when missing or mis-shaped.
    pub fn tensor_with(
        &self,
        key: &str,
        shape: &[usize],
        f: impl FnOnce(&[f32]) -> Vec<f32>,
    ) -> Result<Tensor> {
        if self.weights.shapes_only {
            self.host(key, shape);
            return self.ctx.zeros(&[1]);
        }
        match self.host(key, shape) {
            Some(t) => {
                let v = f(&t.data);
                anyhow::ensure!(v.len() == t.data.len(), "{key}: transform changed the size");
                if self.f16 {
                    self.ctx.weight(&v, shape)
                } else {
                    self.ctx.from_slice(&v, shape)
                }
            }
            None => self.ctx.zeros(shape),
        }
    }

    /// Fails, listing every problem, unless each requested key was found with its shape
    /// and every stored key was requested or matches one of `ignore` (key prefixes).
    pub fn finish(self, model: &str, ignore: &[&str]) -> Result<()> {
        if self.weights.shapes_only {
            return Ok(());
        }
        let used = self.used.into_inner();
        let unexpected: Vec<&String> = self
            .weights
            .tensors
            .keys()
            .filter(|k| !used.contains(*k) && !ignore.iter().any(|p| k.starts_with(p)))
            .collect();
        let missing = self.missing.into_inner();
        let misshaped = self.misshaped.into_inner();
        if missing.is_empty() && misshaped.is_empty() && unexpected.is_empty() {
            return Ok(());
        }
        let list = |v: &[String]| -> String {
            let shown: Vec<&str> = v.iter().take(20).map(String::as_str).collect();
            let more = v.len().saturating_sub(20);
            let tail = if more > 0 {
                format!(", … ({more} more)")
            } else {
                String::new()
            };
            format!("{}{tail}", shown.join(", "))
        };
        let mut msg = format!("weights {} do not fit {model}:", self.weights.source);
        if !missing.is_empty() {
            msg += &format!("\n  missing ({}): {}", missing.len(), list(&missing));
        }
        if !unexpected.is_empty() {
            let u: Vec<String> = unexpected.iter().map(|s| s.to_string()).collect();
            msg += &format!("\n  unexpected ({}): {}", u.len(), list(&u));
        }
        if !misshaped.is_empty() {
            msg += &format!("\n  mis-shaped ({}): {}", misshaped.len(), list(&misshaped));
        }
        bail!(msg)
    }
}

/// A key prefix on a [`Loader`] (`vb.pp("encoder").pp("layer.0")` reads `encoder.layer.0.*`).
#[derive(Clone)]
pub struct Vb<'a> {
    loader: &'a Loader<'a>,
    prefix: String,
}

impl<'a> Vb<'a> {
    pub fn pp(&self, name: impl std::fmt::Display) -> Vb<'a> {
        Vb {
            loader: self.loader,
            prefix: self.key(&name.to_string()),
        }
    }

    pub fn key(&self, name: &str) -> String {
        if self.prefix.is_empty() {
            name.to_string()
        } else {
            format!("{}.{name}", self.prefix)
        }
    }

    pub fn get(&self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.loader.tensor(&self.key(name), shape)
    }

    pub fn host(&self, name: &str, shape: &[usize]) -> Option<Cow<'a, HostTensor>> {
        self.loader.host(&self.key(name), shape)
    }

    /// See [`Loader::tensor_with`].
    pub fn get_with(
        &self,
        name: &str,
        shape: &[usize],
        f: impl FnOnce(&[f32]) -> Vec<f32>,
    ) -> Result<Tensor> {
        self.loader.tensor_with(&self.key(name), shape, f)
    }

    pub fn contains(&self, name: &str) -> bool {
        self.loader.weights.get(&self.key(name)).is_some()
    }

    pub fn skip(&self, name: &str) {
        self.loader.skip(&self.key(name))
    }

    pub fn ctx(&self) -> &'a Ctx {
        self.loader.ctx
    }
}

impl Weights {
    /// Writes every tensor as f32 safetensors (keys sorted), with `metadata`.
    pub fn save(&self, path: &Path, metadata: Option<HashMap<String, String>>) -> Result<()> {
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = self
            .tensors
            .iter()
            .map(|(k, t)| {
                let b: Vec<u8> = t.data.iter().flat_map(|v| v.to_le_bytes()).collect();
                (k.clone(), b, t.shape.clone())
            })
            .collect();
        let views = bytes
            .iter()
            .map(|(k, b, s)| {
                let v =
                    safetensors::tensor::TensorView::new(safetensors::Dtype::F32, s.clone(), b)?;
                Ok((k.clone(), v))
            })
            .collect::<Result<Vec<_>>>()?;
        safetensors::tensor::serialize_to_file(views, metadata, path)
            .with_context(|| format!("writing {}", path.display()))
    }
}

impl Weights {
    /// Stored copies of the values [`Weights::random`]`(seed)` hands out for `keys` (e.g.
    /// [`Weights::requested`] of a model built from it): saved with [`Weights::save`], they
    /// give a model folder that loads into the same network as the in-memory random one.
    pub fn random_values(seed: u64, keys: &[KeyShape]) -> Result<Weights> {
        let mut w = Weights::new(&format!("random weights (seed {seed})"));
        for (k, shape) in keys {
            let t = random_tensor(seed, k, shape);
            w.insert(k, shape, t.data)?;
        }
        Ok(w)
    }
}

/// The stand-in tensor of [`Weights::random`]: a splitmix64 stream seeded by `seed` and the
/// key's FNV-1a hash, so a weight does not change when other keys are added.
fn random_tensor(seed: u64, key: &str, shape: &[usize]) -> HostTensor {
    let numel: usize = shape.iter().product();
    let mut state = key.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    }) ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    let mut uniform = move || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        2.0 * ((z >> 40) as f32 / 16_777_216.0) - 1.0
    };
    let data = match shape {
        [_] if key.ends_with("weight") => vec![1.0; numel],
        [_] => (0..numel).map(|_| 0.1 * uniform()).collect(),
        _ => {
            let fan_in: usize = shape[1..].iter().product();
            // U(-b, b) has variance b²/3
            let bound = (3.0 / fan_in.max(1) as f32).sqrt();
            (0..numel).map(|_| bound * uniform()).collect()
        }
    };
    HostTensor {
        shape: shape.to_vec(),
        data,
        dtype: "random".into(),
    }
}
