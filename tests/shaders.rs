//! Every WGSL file is parsed and validated by naga, as compiled: files that are composed with
//! a prelude (render kernels) or specialised by text through their module's `shader_sources`
//! (every variant), the rest standalone. The host structs that kernels read are compared
//! with the WGSL structs they mirror.

/// Validates `src`; returns the most storage buffers that one of its entry points uses.
fn validate(name: &str, src: &str) -> u32 {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
    // Parameters live in storage buffers (Gpu::params says why: lavapipe recompiles kernels
    // per uniform value and keeps every variant).
    for (_, g) in module.global_variables.iter() {
        assert!(
            g.space != naga::AddressSpace::Uniform,
            "{name}: {:?} is a uniform buffer; bind parameters as var<storage, read>",
            g.name
        );
    }
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    let info = v
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {e:?}"));
    (0..module.entry_points.len())
        .map(|i| {
            let uses = info.get_entry_point(i);
            module
                .global_variables
                .iter()
                .filter(|(h, g)| {
                    matches!(g.space, naga::AddressSpace::Storage { .. }) && !uses[*h].is_empty()
                })
                .count() as u32
        })
        .max()
        .unwrap_or(0)
}

fn wgsl_files(dir: &std::path::Path, out: &mut Vec<std::path::PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            wgsl_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "wgsl") {
            out.push(p);
        }
    }
}

fn shaders_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

/// Every source as the code compiles it: composed with its prelude, and every variant that
/// text specialisation makes (each from the module's own listing).
fn compiled_sources() -> Vec<(String, String)> {
    let mut v = gsd::render::raster::shader_sources();
    v.extend(gsd::loss::shader_sources());
    v.extend(
        gsd::prior::shader_sources()
            .into_iter()
            .map(|(n, s)| (n.to_string(), s)),
    );
    v.extend(gsd::train::adam::shader_sources());
    // nn kernels and their text specialisations (matmul tiles, f16 variants)
    let nn = gsd::nn::shader_sources();
    assert!(nn.len() > 100, "nn shader variants missing");
    v.extend(nn);
    v
}

#[test]
fn every_wgsl_file_validates() {
    let compiled = compiled_sources();
    let most = compiled
        .iter()
        .map(|(name, src)| validate(name, src))
        .max()
        .unwrap();
    // Gpu::new refuses adapters with fewer (a clear error instead of a failed pipeline)
    assert_eq!(
        most,
        gsd::gpu::Gpu::MIN_STORAGE_BUFFERS,
        "storage buffers of the hungriest kernel"
    );
    let mut files = Vec::new();
    wgsl_files(&shaders_dir(), &mut files);
    assert!(files.len() >= 12, "found only {} shader files", files.len());
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        if !compiled.iter().any(|(_, src)| src.contains(text.trim())) {
            validate(&f.display().to_string(), &text);
        }
    }
}

/// A struct's size and its fields' (name, offset, size) in declaration order.
type Layout = (usize, Vec<(String, usize, usize)>);

/// WGSL file `file` (under shaders/) parsed as compiled: within the first compiled source
/// that holds it whole (a prelude needs its family), else alone.
fn compiled_module(file: &str, compiled: &[(String, String)]) -> naga::Module {
    let text = std::fs::read_to_string(shaders_dir().join(file)).unwrap();
    let src = compiled
        .iter()
        .map(|(_, src)| src.as_str())
        .find(|src| src.contains(text.trim()))
        .unwrap_or(&text);
    naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{file}: {}", e.emit_to_string(src)))
}

fn wgsl_layout(module: &naga::Module, name: &str) -> Layout {
    let ty = module
        .types
        .iter()
        .map(|(_, ty)| ty)
        .find(|ty| ty.name.as_deref() == Some(name))
        .unwrap_or_else(|| panic!("no struct {name}"));
    let naga::TypeInner::Struct { members, span } = &ty.inner else {
        panic!("{name} is not a struct");
    };
    let size_of = |ty| module.types[ty].inner.size(module.to_ctx()) as usize;
    let fields = members
        .iter()
        .map(|m| {
            let name = m.name.clone().unwrap_or_default();
            (name, m.offset as usize, size_of(m.ty))
        })
        .collect();
    (*span as usize, fields)
}

fn host_layout(l: &gsd::gpu::layout::Layout) -> Layout {
    let fields = l.fields.iter();
    let fields = fields.map(|f| (f.name.to_string(), f.offset, f.size));
    (l.size, fields.collect())
}

/// Every host struct that a kernel reads has the layout of the WGSL struct it mirrors: the
/// same fields in the same order at the same offsets, and the same size.
#[test]
fn host_structs_match_wgsl() {
    let compiled = compiled_sources();
    let mirrors = gsd::gpu::layout::mirrors();
    assert!(mirrors.len() >= 11, "host structs missing");
    for m in mirrors {
        let what = format!("{} vs {} of {}", m.layout.rust, m.wgsl_struct, m.wgsl_file);
        let wgsl = wgsl_layout(&compiled_module(m.wgsl_file, &compiled), m.wgsl_struct);
        let host = host_layout(&m.layout);
        let names = |l: &Layout| l.1.iter().map(|f| f.0.clone()).collect::<Vec<_>>();
        assert_eq!(names(&host), names(&wgsl), "{what}: field names");
        assert_eq!(
            host, wgsl,
            "{what}: size, and (name, offset, size) of each field"
        );
    }
}

#[test]
fn specialise_sets_one_declaration() {
    let src = "// x\nconst A: u32 = 4u; // why\nconst AB: u32 = 1u;\nalias T = f32;\n";
    let out = gsd::gpu::specialise(src, &[("const A", "8u".into()), ("alias T", "f16".into())]);
    assert_eq!(
        out,
        "// x\nconst A: u32 = 8u; // why\nconst AB: u32 = 1u;\nalias T = f16;\n"
    );
}

#[test]
#[should_panic(expected = "no line `const B ... = ...;`")]
fn specialise_refuses_a_missing_line() {
    gsd::gpu::specialise("const A: u32 = 4u;\n", &[("const B", "1u".into())]);
}

#[test]
#[should_panic(expected = "more than one line `const A ...`")]
fn specialise_refuses_an_ambiguous_line() {
    let src = "const A: u32 = 4u;\nconst A: u32 = 4u;\n";
    gsd::gpu::specialise(src, &[("const A", "1u".into())]);
}
