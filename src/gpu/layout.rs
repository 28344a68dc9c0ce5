//! Host structs that kernels read as WGSL structs. Each is declared through [`host_struct!`],
//! which records every field, so the shader test can compare the struct with the WGSL one
//! that the kernels are compiled with: a field added, removed or moved on one side only is
//! an error there instead of garbage parameters on the GPU.

/// One field of a host struct.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
}

/// A `#[repr(C)]` host struct: its path, size and fields in declaration order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Layout {
    pub rust: &'static str,
    pub size: usize,
    pub fields: Vec<Field>,
}

/// Declares the struct as written and adds `fn layout()`, which lists its fields from the
/// declaration itself, so none can be left out of the comparison. A struct declared so but
/// missing from [`mirrors`] makes `layout` dead code, which the build warns about.
macro_rules! host_struct {
    (
        $(#[$attr:meta])*
        $vis:vis struct $name:ident {
            $($(#[$field_attr:meta])* $field_vis:vis $field:ident: $ty:ty),* $(,)?
        }
    ) => {
        $(#[$attr])*
        $vis struct $name {
            $($(#[$field_attr])* $field_vis $field: $ty),*
        }

        impl $name {
            pub(crate) fn layout() -> $crate::gpu::layout::Layout {
                $crate::gpu::layout::Layout {
                    rust: concat!(module_path!(), "::", stringify!($name)),
                    size: std::mem::size_of::<$name>(),
                    fields: vec![$($crate::gpu::layout::Field {
                        name: stringify!($field),
                        offset: std::mem::offset_of!($name, $field),
                        size: std::mem::size_of::<$ty>(),
                    }),*],
                }
            }
        }
    };
}
pub(crate) use host_struct;

/// A host struct and the WGSL struct it mirrors.
#[derive(Debug, Clone)]
pub struct Mirror {
    /// The WGSL file, relative to `shaders/`.
    pub wgsl_file: &'static str,
    pub wgsl_struct: &'static str,
    pub layout: Layout,
}

/// Every host struct that a kernel reads, with the WGSL struct it mirrors (for the shader
/// test).
#[doc(hidden)]
pub fn mirrors() -> Vec<Mirror> {
    use crate::{loss, prior, render, train};
    let m = |wgsl_file, wgsl_struct, layout| Mirror {
        wgsl_file,
        wgsl_struct,
        layout,
    };
    vec![
        m(
            "render/common.wgsl",
            "Params",
            render::raster::Params::layout(),
        ),
        m(
            "render/grads.wgsl",
            "Params",
            render::grads::Params::layout(),
        ),
        m(
            "train/adam.wgsl",
            "AdamParams",
            train::adam::AdamParams::layout(),
        ),
        m("train/densify.wgsl", "Cfg", train::densify::Cfg::layout()),
        m("train/finite.wgsl", "Check", train::finite::Check::layout()),
        m(
            "train/regularise.wgsl",
            "Reg",
            train::regularise::Reg::layout(),
        ),
        m("loss/ssim.wgsl", "LossParams", loss::Params::layout()),
        m("loss/depth.wgsl", "DepthParams", loss::DimsCoef::layout()),
        m("loss/binocular.wgsl", "Params", loss::DimsCoef::layout()),
        m(
            "prior/gsd_render.wgsl",
            "Params",
            prior::gsd_render::Params::layout(),
        ),
        m(
            "prior/warp.wgsl",
            "WarpParams",
            prior::warp::Params::layout(),
        ),
    ]
}
