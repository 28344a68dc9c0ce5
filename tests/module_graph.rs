//! The crate's top-level modules depend on each other one way only: the graph of `crate::NAME`
//! paths in their code (comments left out, so doc links may point anywhere) has no cycle.
//! The order it allows: gpu, splat, rng → render → scene, loss, nn → nets → prior → eval →
//! train → cli.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

/// Every `.rs` file under `p` (or `p` itself).
fn sources(p: &Path, out: &mut Vec<std::path::PathBuf>) {
    if p.is_dir() {
        for e in std::fs::read_dir(p).unwrap() {
            sources(&e.unwrap().path(), out);
        }
    } else if p.is_file() && p.extension().is_some_and(|e| e == "rs") {
        out.push(p.to_path_buf());
    }
}

/// The top-level modules `code` names as `crate::NAME`, outside `//` comments.
fn named_modules(code: &str, modules: &BTreeSet<String>) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    for line in code.lines() {
        let line = line.split("//").next().unwrap_or("");
        for (i, _) in line.match_indices("crate::") {
            let rest = &line[i + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            if modules.contains(&name) {
                out.insert(name);
            }
        }
    }
    out
}

/// The top-level module graph of `src/`: module → the modules it names.
fn graph(src: &Path) -> BTreeMap<String, BTreeSet<String>> {
    let mut modules = BTreeSet::new();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let stem = p.file_stem().unwrap().to_string_lossy().to_string();
        let rs = p.extension().is_some_and(|e| e == "rs");
        if stem != "lib" && stem != "main" && (p.is_dir() || rs) {
            modules.insert(stem);
        }
    }
    let mut g = BTreeMap::new();
    for m in &modules {
        let mut files = Vec::new();
        sources(&src.join(m), &mut files);
        sources(&src.join(format!("{m}.rs")), &mut files);
        let mut deps = BTreeSet::new();
        for f in files {
            deps.extend(named_modules(
                &std::fs::read_to_string(f).unwrap(),
                &modules,
            ));
        }
        deps.remove(m);
        g.insert(m.clone(), deps);
    }
    g
}

/// A cycle of `g`, if it has one (depth-first search).
fn find_cycle(g: &BTreeMap<String, BTreeSet<String>>) -> Option<Vec<String>> {
    fn visit(
        g: &BTreeMap<String, BTreeSet<String>>,
        m: &str,
        path: &mut Vec<String>,
        done: &mut BTreeSet<String>,
    ) -> Option<Vec<String>> {
        if let Some(i) = path.iter().position(|p| p == m) {
            let mut c = path[i..].to_vec();
            c.push(m.to_string());
            return Some(c);
        }
        if done.contains(m) {
            return None;
        }
        path.push(m.to_string());
        for d in g.get(m).into_iter().flatten() {
            if let Some(c) = visit(g, d, path, done) {
                return Some(c);
            }
        }
        path.pop();
        done.insert(m.to_string());
        None
    }
    let mut done = BTreeSet::new();
    g.keys()
        .find_map(|m| visit(g, m, &mut Vec::new(), &mut done))
}

#[test]
fn the_module_graph_has_no_cycle() {
    let g = graph(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"));
    assert!(g.len() >= 11, "modules found: {g:?}");
    if let Some(c) = find_cycle(&g) {
        panic!("module cycle: {}\ngraph: {g:#?}", c.join(" → "));
    }
    // the layers the brief names stay in their order
    for (low, high) in [("splat", "render"), ("eval", "train"), ("prior", "train")] {
        assert!(!g[low].contains(high), "{low} names {high}: {g:#?}");
    }
}

/// The check itself sees a cycle, one hidden behind a comment does not count, and a path
/// inside a `use` group counts.
#[test]
fn the_cycle_check_can_fail() {
    let modules: BTreeSet<String> = ["a", "b", "c"].map(String::from).into();
    let code_a = "use crate::b::X;\n// crate::c in a comment\nlet y = crate::c::f(); // crate::a";
    let deps = named_modules(code_a, &modules);
    assert_eq!(deps, ["b", "c"].map(String::from).into());
    let mut g = BTreeMap::new();
    g.insert("a".to_string(), deps);
    g.insert("b".to_string(), BTreeSet::new());
    g.insert("c".to_string(), ["b".to_string()].into());
    assert_eq!(find_cycle(&g), None);
    g.insert("b".to_string(), ["a".to_string()].into());
    assert_eq!(
        find_cycle(&g),
        Some(["a", "b", "a"].map(String::from).to_vec())
    );
}
