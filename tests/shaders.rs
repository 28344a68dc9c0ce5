//! Every WGSL kernel family parses and validates with naga (as compiled: prelude + family).

fn validate(name: &str, src: &str) {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
    let mut v = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::all(),
    );
    v.validate(&module)
        .unwrap_or_else(|e| panic!("{name}: {e:?}"));
}

#[test]
fn render_shaders_validate() {
    let sources = gsd::render::raster::shader_sources();
    assert!(sources.len() >= 3);
    for (name, src) in sources {
        validate(name, &src);
    }
}
