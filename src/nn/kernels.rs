//! WGSL sources of the nn kernels and their specialisation by text (naga's SPIR-V writer
//! cannot take `override` expressions, so a variant rewrites `const` and `alias` lines).

use crate::gpu::specialise;

pub(crate) const ELEMENTWISE: &str = include_str!("../../shaders/nn/elementwise.wgsl");
pub(crate) const COPY: &str = include_str!("../../shaders/nn/copy.wgsl");
pub(crate) const REDUCE: &str = include_str!("../../shaders/nn/reduce.wgsl");
pub(crate) const ROWS: &str = include_str!("../../shaders/nn/rows.wgsl");
pub(crate) const CONV: &str = include_str!("../../shaders/nn/conv.wgsl");
pub(crate) const ATTENTION: &str = include_str!("../../shaders/nn/attention.wgsl");
pub(crate) const ATTENTION_SG: &str = include_str!("../../shaders/nn/attention_subgroup.wgsl");
pub(crate) const MATMUL: &str = include_str!("../../shaders/nn/matmul.wgsl");
pub(crate) const MATMUL_ROWS: &str = include_str!("../../shaders/nn/matmul_rows.wgsl");

/// Makes `alias name = f32;` an alias of f16 and enables the f16 extension.
pub(crate) fn to_f16(src: &str, alias: &str) -> String {
    let f16 = specialise(src, &[(&format!("alias {alias}"), "f16".to_string())]);
    format!("enable f16;\n{f16}")
}

/// `RUN` of the elementwise and copy kernels on CPU adapters.
pub(crate) const CPU_RUN: usize = 16;

/// The cache name of a kernel specialised to `RUN` = `run` (`_run{run}` appended unless 1).
pub(crate) fn run_name(name: &str, run: usize) -> String {
    match run {
        1 => name.to_string(),
        _ => format!("{name}_run{run}"),
    }
}

/// `src` with `RUN` = `run`.
pub(crate) fn run_source(src: &str, run: usize) -> String {
    specialise(src, &[("const RUN", format!("{run}u"))])
}

fn with_run(name: &str, src: &str, run: usize) -> (String, String) {
    (run_name(name, run), run_source(src, run))
}

/// Every source as compiled (specialisations included), for validation.
pub fn shader_sources() -> Vec<(String, String)> {
    let mut v = vec![
        ("nn/elementwise".to_string(), ELEMENTWISE.to_string()),
        ("nn/copy".to_string(), COPY.to_string()),
        ("nn/copy_f16".to_string(), to_f16(COPY, "SRC")),
        ("nn/reduce".to_string(), REDUCE.to_string()),
        ("nn/rows".to_string(), ROWS.to_string()),
        ("nn/conv".to_string(), CONV.to_string()),
        ("nn/pool".to_string(), super::ops::pool::POOL.to_string()),
        ("nn/attention".to_string(), ATTENTION.to_string()),
        (
            "nn/attention_subgroup".to_string(),
            ATTENTION_SG.to_string(),
        ),
    ];
    for wg in [8, 16, 32, 64] {
        v.push((
            format!("nn/rows_sg{wg}"),
            super::ops::rows::rows_subgroup_source(wg),
        ));
    }
    v.push(with_run("nn/elementwise", ELEMENTWISE, CPU_RUN));
    v.push(with_run("nn/copy", COPY, CPU_RUN));
    v.push(with_run("nn/copy_f16", &to_f16(COPY, "SRC"), CPU_RUN));
    v.extend(super::ops::matmul::variants());
    v
}
