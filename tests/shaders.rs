//! Every WGSL file is parsed and validated by naga, as compiled: files that are composed with
//! a prelude (render kernels) through their module's `shader_sources`, the rest standalone.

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

#[test]
fn every_wgsl_file_validates() {
    let mut composed = gsd::render::raster::shader_sources();
    composed.extend(gsd::loss::shader_sources());
    composed.extend(gsd::prior::shader_sources());
    // nn kernels and their text specialisations (matmul tiles, f16 variants)
    let nn: Vec<(&str, String)> = gsd::nn::shader_sources()
        .into_iter()
        .map(|(n, s)| (&*Box::leak(n.into_boxed_str()), s))
        .collect();
    assert!(nn.len() > 100, "nn shader variants missing");
    composed.extend(nn);
    let most = composed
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
    wgsl_files(
        &std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders"),
        &mut files,
    );
    assert!(files.len() >= 12, "found only {} shader files", files.len());
    for f in files {
        let text = std::fs::read_to_string(&f).unwrap();
        if !composed.iter().any(|(_, src)| src.contains(text.trim())) {
            validate(&f.display().to_string(), &text);
        }
    }
}
