//! Config sections owned by one regulariser: the part of [`super::config::TrainConfig`] that
//! only its objective or strategy reads. Such a section is a typed struct in the owner's own
//! file with [`Section`] implemented (its key, its range checks); the owner's registration line
//! ([`super::objective::OBJECTIVES`] or [`super::strategy::STRATEGIES`]) names it, and the config
//! then carries it like a field of its own: defaults, presets, `--set KEY.FIELD=…`, range
//! checks, `config.json` and checkpoints. Adding a regulariser is its file and that one line.
//!
//! The sections the trainer and the command line read themselves (the learning rates,
//! densification, the depth loss that `--mono-depth` turns on, the GSD prior) stay plain
//! fields of `TrainConfig`.

use super::config::Check;
use anyhow::{bail, Context, Result};
use serde::de::DeserializeOwned;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;
use std::any::Any;
use std::collections::BTreeMap;

/// A regulariser's config section (module docs).
pub trait Section:
    Serialize + DeserializeOwned + Default + Clone + PartialEq + std::fmt::Debug + Send + Sync + 'static
{
    /// Its key in the config (`drop` in `"drop": {"rate": 0.1}` and `--set drop.rate=0.1`).
    const KEY: &'static str;

    /// Its numeric settings with their ranges, for [`super::config::TrainConfig::validate`];
    /// `iters` is the run's schedule length (settings that name a step lie within it).
    fn checks(&self, iters: u32) -> Vec<Check>;

    /// Fills the settings whose default depends on the schedule with the values they take
    /// (what `config.json` of a run records).
    fn resolve(&mut self, _iters: u32) {}
}

/// A registered section, as its owner's registration line names it.
#[derive(Clone, Copy)]
pub struct SectionDef {
    pub key: &'static str,
    default: fn() -> Box<dyn AnySection>,
    parse: fn(Value) -> Result<Box<dyn AnySection>>,
}

impl SectionDef {
    /// The registration of section `T`.
    pub const fn of<T: Section>() -> SectionDef {
        SectionDef {
            key: T::KEY,
            default: default_of::<T>,
            parse: parse_of::<T>,
        }
    }
}

fn default_of<T: Section>() -> Box<dyn AnySection> {
    Box::new(T::default())
}

/// The section from its JSON object, keys missing from it at their defaults.
fn parse_of<T: Section>(v: Value) -> Result<Box<dyn AnySection>> {
    Ok(Box::new(serde_json::from_value::<T>(v)?))
}

/// A section behind its type (what [`Sections`] holds).
trait AnySection: std::fmt::Debug + Send + Sync {
    fn to_value(&self) -> Value;
    fn clone_box(&self) -> Box<dyn AnySection>;
    fn checks(&self, iters: u32) -> Vec<Check>;
    fn resolve(&mut self, iters: u32);
    fn as_any(&self) -> &dyn Any;
    fn as_any_mut(&mut self) -> &mut dyn Any;
}

impl<T: Section> AnySection for T {
    fn to_value(&self) -> Value {
        serde_json::to_value(self).expect("a config section serialises")
    }
    fn clone_box(&self) -> Box<dyn AnySection> {
        Box::new(self.clone())
    }
    fn checks(&self, iters: u32) -> Vec<Check> {
        Section::checks(self, iters)
    }
    fn resolve(&mut self, iters: u32) {
        Section::resolve(self, iters)
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
    fn as_any_mut(&mut self) -> &mut dyn Any {
        self
    }
}

/// Every registered section, in registration order (objectives, then strategies).
fn registered() -> impl Iterator<Item = SectionDef> {
    let objectives = super::objective::OBJECTIVES
        .iter()
        .filter_map(|d| d.section);
    let strategies = super::strategy::STRATEGIES.iter().filter_map(|d| d.section);
    objectives.chain(strategies)
}

/// The registered sections of one config, by key (each present: absent ones take their
/// defaults when the config is read).
#[derive(Debug)]
pub struct Sections(BTreeMap<&'static str, Box<dyn AnySection>>);

impl Sections {
    /// Section `T`. Panics when `T` is not registered: a line missing from the code, not a
    /// fault of the user's config.
    pub fn get<T: Section>(&self) -> &T {
        self.0
            .get(T::KEY)
            .and_then(|s| s.as_any().downcast_ref())
            .unwrap_or_else(|| panic!("config section {:?} is not registered", T::KEY))
    }

    /// Section `T`, to change (see [`Self::get`]).
    pub fn get_mut<T: Section>(&mut self) -> &mut T {
        self.0
            .get_mut(T::KEY)
            .and_then(|s| s.as_any_mut().downcast_mut())
            .unwrap_or_else(|| panic!("config section {:?} is not registered", T::KEY))
    }

    /// Every section's range checks.
    pub fn checks(&self, iters: u32) -> Vec<Check> {
        self.0.values().flat_map(|s| s.checks(iters)).collect()
    }

    /// Resolves every section ([`Section::resolve`]).
    pub fn resolve(&mut self, iters: u32) {
        for s in self.0.values_mut() {
            s.resolve(iters);
        }
    }

    /// From the config's keys that are not its own fields: each must be a registered section.
    fn from_map(mut map: serde_json::Map<String, Value>) -> Result<Sections> {
        let mut out = BTreeMap::new();
        for def in registered() {
            let section = match map.remove(def.key) {
                Some(v) => (def.parse)(v).with_context(|| format!("field {:?}", def.key))?,
                None => (def.default)(),
            };
            out.insert(def.key, section);
        }
        if let Some(k) = map.keys().next() {
            bail!("unknown field `{k}`");
        }
        Ok(Sections(out))
    }
}

impl Default for Sections {
    fn default() -> Self {
        Sections(registered().map(|d| (d.key, (d.default)())).collect())
    }
}

impl Clone for Sections {
    fn clone(&self) -> Self {
        Sections(self.0.iter().map(|(k, s)| (*k, s.clone_box())).collect())
    }
}

impl PartialEq for Sections {
    fn eq(&self, other: &Self) -> bool {
        self.0.len() == other.0.len()
            && self
                .0
                .iter()
                .all(|(k, s)| other.0.get(k).is_some_and(|o| o.to_value() == s.to_value()))
    }
}

impl Serialize for Sections {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        s.collect_map(self.0.iter().map(|(k, v)| (*k, v.to_value())))
    }
}

impl<'de> Deserialize<'de> for Sections {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        let map = serde_json::Map::<String, Value>::deserialize(d)?;
        Sections::from_map(map).map_err(|e| serde::de::Error::custom(format!("{e:#}")))
    }
}
