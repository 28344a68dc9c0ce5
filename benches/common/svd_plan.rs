//! Shared by the SVD and GSD benches: FLOPs of one call of each SVD network counted from the
//! shapes (convs, linears and the attention products, 2 per multiply-add; norms, activations
//! and copies not counted), the UNet's weight bytes and planned no-grad peak, and the
//! published configs.
#![allow(dead_code)]

use gsd::nets::svd_unet::{UNetSpatioTemporalConditionModel, UNetSpatioTemporalConfig};
use gsd::nets::svd_vae::AutoencoderKLTemporalDecoderConfig;
use gsd::nets::vit::ViTConfig;
use gsd::nets::{ClipVisionConfig, DPTConfig, Weights};
use gsd::nn::pool::size_class;
use gsd::nn::Ctx;

/// FLOPs of one UNet call on [B, F, C, h, w], walking the blocks as the model builds them.
pub struct Count {
    flops: f64,
    /// batch·frames
    bf: f64,
    batch: f64,
    frames: f64,
    temb: f64,
}

impl Count {
    pub fn linear(&mut self, rows: f64, n_in: usize, n_out: usize) {
        self.flops += 2.0 * rows * (n_in * n_out) as f64;
    }

    pub fn conv(&mut self, c_in: usize, c_out: usize, k: usize, h: usize, w: usize) {
        self.flops += 2.0 * self.bf * (h * w * c_in * c_out * k) as f64;
    }

    pub fn resnet(&mut self, c_in: usize, c_out: usize, h: usize, w: usize) {
        self.conv(c_in, c_out, 9, h, w);
        self.conv(c_out, c_out, 9, h, w);
        if c_in != c_out {
            self.conv(c_in, c_out, 1, h, w);
        }
        // temporal (3,1,1) convs and both time projections
        self.conv(c_out, c_out, 3, h, w);
        self.conv(c_out, c_out, 3, h, w);
        self.linear(2.0 * self.bf, self.temb as usize, c_out);
    }

    /// One BasicTransformerBlock's attention + feed-forward over `n` tokens of width `c`,
    /// self-attention in groups of `len` tokens, cross-attention to one context token of `dc`.
    pub fn block(&mut self, n: f64, c: usize, len: f64, dc: usize) {
        let c2 = (c * c) as f64;
        self.flops += 2.0 * n * c2 * 4.0 + 4.0 * n * len * c as f64; // attn1
        self.flops += 2.0 * n * c2 * 2.0 + 2.0 * 2.0 * self.batch * (dc * c) as f64; // attn2 q, out, k, v
        self.flops += 4.0 * n * c as f64; // attn2 products with one key
        self.flops += 2.0 * n * c2 * 12.0; // GEGLU: C→8C, 4C→C
    }

    pub fn transformer(&mut self, c: usize, layers: usize, dc: usize, h: usize, w: usize) {
        let hw = (h * w) as f64;
        let n = self.bf * hw;
        self.linear(n, c, c);
        self.linear(n, c, c);
        self.linear(self.frames, c, 4 * c);
        self.linear(self.frames, 4 * c, c);
        for _ in 0..layers {
            self.block(n, c, hw, dc);
            self.flops += 2.0 * n * (c * c) as f64 * 12.0; // ff_in
            self.block(n, c, self.frames, dc);
        }
    }
}

pub fn unet_flops(c: &UNetSpatioTemporalConfig, b: usize, f: usize, h: usize, w: usize) -> f64 {
    let lv = c.levels().expect("valid config");
    let ch = &c.block_out_channels;
    let n = ch.len();
    let mut k = Count {
        flops: 0.0,
        bf: (b * f) as f64,
        batch: b as f64,
        frames: f as f64,
        temb: (4 * ch[0]) as f64,
    };
    k.conv(c.in_channels, ch[0], 9, h, w);
    let (mut hh, mut ww) = (h, w);
    let mut sizes = vec![];
    let mut c_in = ch[0];
    for (i, &c_i) in ch.iter().enumerate() {
        for l in 0..lv.layers[i] {
            k.resnet(if l == 0 { c_in } else { c_i }, c_i, hh, ww);
            if c.down_block_types[i].starts_with("CrossAttn") {
                k.transformer(c_i, lv.transformer_layers[i], lv.cross_dim[i], hh, ww);
            }
        }
        sizes.push((hh, ww));
        if i + 1 < n {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
            k.conv(c_i, c_i, 9, hh, ww);
        }
        c_in = c_i;
    }
    let top = ch[n - 1];
    k.resnet(top, top, hh, ww);
    k.transformer(
        top,
        lv.transformer_layers[n - 1],
        lv.cross_dim[n - 1],
        hh,
        ww,
    );
    k.resnet(top, top, hh, ww);
    let mut prev = top;
    for i in 0..n {
        let lvl = n - 1 - i;
        let c_out = ch[lvl];
        let skip_in = ch[lvl.saturating_sub(1)];
        let layers = lv.layers[lvl] + 1;
        (hh, ww) = sizes[lvl];
        for l in 0..layers {
            let skip = if l + 1 == layers { skip_in } else { c_out };
            k.resnet(if l == 0 { prev } else { c_out } + skip, c_out, hh, ww);
            if c.up_block_types[i].starts_with("CrossAttn") {
                let t = lv.transformer_layers[lvl];
                k.transformer(c_out, t, lv.cross_dim[lvl], hh, ww);
            }
        }
        if i + 1 < n {
            let (uh, uw) = sizes[lvl - 1];
            k.conv(c_out, c_out, 9, uh, uw);
        }
        prev = c_out;
    }
    k.conv(ch[0], c.out_channels, 9, h, w);
    k.flops
}

/// Bytes of the weights as the loader stores them (with `f16`: rank ≥ 2 as f16, the rest f32).
pub fn weight_bytes(ctx: &Ctx, c: &UNetSpatioTemporalConfig, f16: bool) -> (u64, usize) {
    let w = Weights::shapes_only();
    UNetSpatioTemporalConditionModel::new(ctx, c, &w).expect("builds");
    requested_bytes(&w, f16)
}

/// The plan's peak for a no-grad call on [B·F] frames of h×w latents: the weights (as the
/// pool allocates them), every
/// skip state (held until its up layer), the hidden state at the deepest point, and the
/// largest transient of one block: in a level-ℓ transformer with C channels over N tokens,
/// ~14 N·C-sized f32 tensors alive at once (residual, norms, q/k/v before and after the
/// head permute, attention output, sums) plus the GEGLU projection [N, 8C] (run in row
/// blocks under the binding limit, so one block's worth where N·8C exceeds it).
pub fn planned_peak(
    ctx: &Ctx,
    c: &UNetSpatioTemporalConfig,
    f16: bool,
    (bf, h, w): (usize, usize, usize),
) -> u64 {
    let shapes = Weights::shapes_only();
    UNetSpatioTemporalConditionModel::new(ctx, c, &shapes).expect("builds");
    let weights = allocated_bytes(&shapes, f16);
    let lv = c.levels().expect("valid config");
    let ch = &c.block_out_channels;
    let limit = ctx
        .gpu
        .info
        .max_storage_binding
        .min(ctx.gpu.info.max_buffer_size);
    let f32s = |n: usize| n as u64 * 4;
    let (mut hh, mut ww) = (h, w);
    let mut skips = f32s(bf * ch[0] * h * w);
    let mut transient = 0u64;
    for (i, &c_i) in ch.iter().enumerate() {
        let n = bf * hh * ww;
        skips += f32s(n * c_i) * lv.layers[i] as u64;
        let geglu = f32s(n * 8 * c_i).min(limit);
        transient = transient.max(14 * f32s(n * c_i) + geglu);
        if i + 1 < ch.len() {
            hh = hh.div_ceil(2);
            ww = ww.div_ceil(2);
            skips += f32s(bf * c_i * hh * ww);
        }
    }
    weights + skips + transient
}

/// FLOPs of the VAE's convolutions, linear layers and attention products.
pub struct VaeFlops {
    total: f64,
}

impl VaeFlops {
    pub fn conv(&mut self, n: usize, cin: usize, cout: usize, taps: usize, h: usize, w: usize) {
        self.total += 2.0 * (n * cin * cout * taps * h * w) as f64;
    }

    pub fn resnet(&mut self, n: usize, cin: usize, cout: usize, h: usize, w: usize) {
        self.conv(n, cin, cout, 9, h, w);
        self.conv(n, cout, cout, 9, h, w);
        if cin != cout {
            self.conv(n, cin, cout, 1, h, w);
        }
    }

    /// SpatioTemporalResBlock: the 2-D block and two (3, 1, 1) convs.
    pub fn st_resnet(&mut self, n: usize, cin: usize, cout: usize, h: usize, w: usize) {
        self.resnet(n, cin, cout, h, w);
        self.conv(n, cout, cout, 3, h, w);
        self.conv(n, cout, cout, 3, h, w);
    }

    pub fn attention(&mut self, n: usize, c: usize, h: usize, w: usize) {
        let l = h * w;
        self.total += 2.0 * (4 * n * l * c * c) as f64 + 4.0 * (n * l * l * c) as f64;
    }
}

pub fn encode_flops(c: &AutoencoderKLTemporalDecoderConfig, n: usize, h: usize, w: usize) -> f64 {
    let bc = &c.block_out_channels;
    let mut f = VaeFlops { total: 0.0 };
    let (mut h, mut w) = (h, w);
    f.conv(n, c.in_channels, bc[0], 9, h, w);
    let mut prev = bc[0];
    for (i, &out) in bc.iter().enumerate() {
        for j in 0..c.layers_per_block {
            f.resnet(n, if j == 0 { prev } else { out }, out, h, w);
        }
        if i + 1 < bc.len() {
            (h, w) = ((h - 2) / 2 + 1, (w - 2) / 2 + 1);
            f.conv(n, out, out, 9, h, w);
        }
        prev = out;
    }
    f.resnet(n, prev, prev, h, w);
    f.attention(n, prev, h, w);
    f.resnet(n, prev, prev, h, w);
    f.conv(n, prev, 2 * c.latent_channels, 9, h, w);
    f.conv(n, 2 * c.latent_channels, 2 * c.latent_channels, 1, h, w);
    f.total
}

pub fn decode_flops(c: &AutoencoderKLTemporalDecoderConfig, n: usize, h: usize, w: usize) -> f64 {
    let bc = &c.block_out_channels;
    let last = *bc.last().unwrap();
    let mut f = VaeFlops { total: 0.0 };
    let (mut h, mut w) = (h, w);
    f.conv(n, c.latent_channels, last, 9, h, w);
    f.st_resnet(n, last, last, h, w);
    if c.layers_per_block > 1 {
        f.attention(n, last, h, w);
        f.st_resnet(n, last, last, h, w);
    }
    let mut prev = last;
    for (i, &out) in bc.iter().rev().enumerate() {
        for j in 0..=c.layers_per_block {
            f.st_resnet(n, if j == 0 { prev } else { out }, out, h, w);
        }
        if i + 1 < bc.len() {
            (h, w) = (2 * h, 2 * w);
            f.conv(n, out, out, 9, h, w);
        }
        prev = out;
    }
    f.conv(n, bc[0], c.out_channels, 9, h, w);
    f.conv(n, c.out_channels, c.out_channels, 3, h, w);
    f.total
}

/// vae/config.json of stabilityai/stable-video-diffusion-img2vid[-xt]
/// (../shared/reference/svd/configs_img2vid_xt.json).
pub fn vae_published() -> AutoencoderKLTemporalDecoderConfig {
    AutoencoderKLTemporalDecoderConfig::from_json(
        r#"{"_class_name": "AutoencoderKLTemporalDecoder", "block_out_channels": [128, 256, 512, 512],
            "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D", "DownEncoderBlock2D",
            "DownEncoderBlock2D"], "force_upcast": true, "in_channels": 3, "latent_channels": 4,
            "layers_per_block": 2, "out_channels": 3, "sample_size": 768, "scaling_factor": 0.18215}"#,
    )
    .unwrap()
}

/// FLOPs of one CLIP vision call on B images: the patch conv, per layer the q/k/v/out
/// projections, both attention products over all tokens and the MLP, and the projection of
/// the class token.
pub fn clip_flops(c: &ClipVisionConfig, b: usize) -> f64 {
    let (d, t) = (c.hidden_size as f64, c.tokens() as f64);
    let patches = t - 1.0;
    let patch = 2.0 * patches * d * (c.num_channels * c.patch_size * c.patch_size) as f64;
    let layer = 2.0 * t * d * d * 4.0
        + 2.0 * 2.0 * t * t * d
        + 2.0 * 2.0 * t * d * c.intermediate_size as f64;
    let proj = 2.0 * d * c.projection_dim as f64;
    b as f64 * (patch + c.num_hidden_layers as f64 * layer + proj)
}

/// image_encoder/config.json of stabilityai/stable-video-diffusion-img2vid[-xt]
/// (../shared/reference/svd/configs_img2vid_xt.json): OpenCLIP ViT-H/14.
pub fn clip_published() -> ClipVisionConfig {
    ClipVisionConfig::from_json(
        r#"{"architectures": ["CLIPVisionModelWithProjection"], "hidden_act": "gelu",
            "hidden_size": 1280, "image_size": 224, "intermediate_size": 5120,
            "layer_norm_eps": 1e-05, "model_type": "clip_vision_model", "num_attention_heads": 16,
            "num_channels": 3, "num_hidden_layers": 32, "patch_size": 14, "projection_dim": 1024}"#,
    )
    .unwrap()
}

/// FLOPs of a ViT encoder over `tokens` tokens of width `d` (per layer the q/k/v/out
/// projections, both attention products and the MLP).
pub fn vit_layers_flops(d: usize, tokens: usize, layers: usize, inter: usize) -> f64 {
    let (d, t) = (d as f64, tokens as f64);
    layers as f64 * (2.0 * t * d * d * 4.0 + 4.0 * t * t * d + 4.0 * t * d * inter as f64)
}

/// FLOPs of one DINO ViT call on one `size`² image: patch embedding and the layers.
pub fn vit_flops(c: &ViTConfig) -> f64 {
    let p = c.image_size / c.patch_size;
    let patch = 2.0 * (p * p * c.hidden_size * c.num_channels * c.patch_size.pow(2)) as f64;
    patch
        + vit_layers_flops(
            c.hidden_size,
            p * p + 1,
            c.num_hidden_layers,
            c.intermediate_size,
        )
}

/// FLOPs of DPT-Hybrid (BiT-R50 stem and three bottleneck stages, ViT-B/16 on the 1/16 map,
/// the neck's reassemble convs and fusion units, the depth head) on one h×w image;
/// approximate: 1×1 resampling convs and norms are left out.
pub fn dpt_hybrid_flops(c: &DPTConfig, h: usize, w: usize) -> f64 {
    let conv = |cin: usize, cout: usize, k: usize, h: usize, w: usize| {
        2.0 * (cin * cout * k * k * h * w) as f64
    };
    let mut f = conv(3, 64, 7, h / 2, w / 2);
    let (mut cin, mut s) = (64, 4);
    for (&depth, &out) in [3usize, 4, 9].iter().zip(&[256usize, 512, 1024]) {
        let mid = out / 4;
        let (hh, ww) = (h / s, w / s);
        for b in 0..depth {
            f += conv(cin, mid, 1, hh, ww) + conv(mid, mid, 3, hh, ww) + conv(mid, out, 1, hh, ww);
            if b == 0 {
                f += conv(cin, out, 1, hh, ww);
            }
            cin = out;
        }
        s *= 2;
    }
    s /= 2;
    let tokens = (h / s) * (w / s) + 1;
    f += conv(1024, c.hidden_size, 1, h / s, w / s);
    f += vit_layers_flops(
        c.hidden_size,
        tokens,
        c.num_hidden_layers,
        c.intermediate_size,
    );
    let fu = c.fusion_hidden_size;
    // four reassembled maps at 1/4 … 1/32, each a 3×3 conv to the fusion width and a fusion
    // stage of two residual units (two 3×3 convs each), then the head at 1/2 and full size
    for (i, &nc) in c.neck_hidden_sizes.iter().enumerate() {
        let (hh, ww) = (h / (4 << i), w / (4 << i));
        f += conv(nc, fu, 3, hh, ww) + 4.0 * conv(fu, fu, 3, hh, ww);
    }
    f + conv(fu, fu / 2, 3, h / 2, w / 2) + conv(fu / 2, 32, 3, h, w) + conv(32, 1, 1, h, w)
}

/// Intel/dpt-hybrid-midas's config.json (the BiT backbone is transformers' default for
/// DPT-Hybrid, as that file leaves it).
pub fn dpt_hybrid_published() -> DPTConfig {
    DPTConfig::from_json(
        r#"{"architectures": ["DPTForDepthEstimation"], "backbone_featmap_shape": [1, 1024, 24, 24],
            "backbone_out_indices": [2, 5, 8, 11], "fusion_hidden_size": 256, "hidden_act": "gelu",
            "hidden_size": 768, "image_size": 384, "intermediate_size": 3072, "is_hybrid": true,
            "layer_norm_eps": 1e-12, "model_type": "dpt", "neck_hidden_sizes": [256, 512, 768, 768],
            "neck_ignore_stages": [0, 1], "num_attention_heads": 12, "num_channels": 3,
            "num_hidden_layers": 12, "patch_size": 16, "qkv_bias": true, "readout_type": "project",
            "reassemble_factors": [1, 1, 1, 0.5]}"#,
    )
    .unwrap()
}

/// facebook/dino-vits16's config.json.
pub fn dino_vits16_published() -> ViTConfig {
    ViTConfig::from_json(
        r#"{"architectures": ["ViTModel"], "hidden_act": "gelu", "hidden_size": 384,
            "image_size": 224, "intermediate_size": 1536, "layer_norm_eps": 1e-12,
            "model_type": "vit", "num_attention_heads": 6, "num_channels": 3,
            "num_hidden_layers": 12, "patch_size": 16, "qkv_bias": true}"#,
    )
    .unwrap()
}

/// Bytes and count of the parameters a model requests when built from `w` (shapes only),
/// stored as the loader stores them (with `f16`: rank ≥ 2 as f16, the rest f32).
/// Bytes the pool allocates for the weights: each tensor in its size class (up to 25% over
/// its bytes).
pub fn allocated_bytes(w: &Weights, f16: bool) -> u64 {
    w.requested()
        .iter()
        .map(|(_, s)| {
            let half = f16 && s.len() >= 2;
            size_class(s.iter().product::<usize>() as u64 * if half { 2 } else { 4 })
        })
        .sum()
}

pub fn requested_bytes(w: &Weights, f16: bool) -> (u64, usize) {
    let req = w.requested();
    let bytes = req
        .iter()
        .map(|(_, s)| {
            let half = f16 && s.len() >= 2;
            s.iter().product::<usize>() as u64 * if half { 2 } else { 4 }
        })
        .sum();
    (
        bytes,
        req.iter().map(|(_, s)| s.iter().product::<usize>()).sum(),
    )
}
