//! Configs of the real checkpoints gsd uses, in their `config.json` form, so benchmarks (and
//! anyone without the files) can build the real-size networks with
//! [`Weights::random`](super::Weights::random) weights. A real checkpoint's own config.json
//! always wins when it is present.

/// facebook/dino-vits16 (ViT-S/16, 21.7 M parameters).
pub const DINO_VITS16: &str = r#"{
  "architectures": ["ViTModel"],
  "attention_probs_dropout_prob": 0.0,
  "hidden_act": "gelu",
  "hidden_dropout_prob": 0.0,
  "hidden_size": 384,
  "image_size": 224,
  "initializer_range": 0.02,
  "intermediate_size": 1536,
  "layer_norm_eps": 1e-12,
  "model_type": "vit",
  "num_attention_heads": 6,
  "num_channels": 3,
  "num_hidden_layers": 12,
  "patch_size": 16,
  "qkv_bias": true,
  "torch_dtype": "float32"
}"#;

/// Intel/dpt-hybrid-midas (BiT-R50 stem + ViT-B/16, 123 M parameters): the depth prior FSGS
/// uses. Written from transformers' DPTConfig defaults for `is_hybrid` (BiT stages included)
/// and the model's published sizes; not compared with the Hub file (not available here).
pub const DPT_HYBRID_MIDAS: &str = r#"{
  "architectures": ["DPTForDepthEstimation"],
  "add_projection": false,
  "attention_probs_dropout_prob": 0.0,
  "backbone_config": {
    "depths": [3, 4, 9],
    "embedding_dynamic_padding": true,
    "embedding_size": 64,
    "global_padding": "same",
    "hidden_act": "relu",
    "hidden_sizes": [256, 512, 1024, 2048],
    "layer_type": "bottleneck",
    "model_type": "bit",
    "num_channels": 3,
    "num_groups": 32,
    "out_features": ["stage1", "stage2", "stage3"],
    "width_factor": 1
  },
  "backbone_featmap_shape": [1, 1024, 24, 24],
  "backbone_out_indices": [2, 5, 8, 11],
  "fusion_hidden_size": 256,
  "head_in_index": -1,
  "hidden_act": "gelu",
  "hidden_dropout_prob": 0.0,
  "hidden_size": 768,
  "image_size": 384,
  "intermediate_size": 3072,
  "is_hybrid": true,
  "layer_norm_eps": 1e-12,
  "model_type": "dpt",
  "neck_hidden_sizes": [256, 512, 768, 768],
  "neck_ignore_stages": [0, 1],
  "num_attention_heads": 12,
  "num_channels": 3,
  "num_hidden_layers": 12,
  "patch_size": 16,
  "qkv_bias": true,
  "readout_type": "project",
  "reassemble_factors": [1, 1, 1, 0.5],
  "use_batch_norm_in_fusion_residual": false,
  "use_bias_in_fusion_residual": null
}"#;

/// The published Stable Video Diffusion `scheduler/scheduler_config.json` (img2vid and
/// img2vid-xt share it).
pub const SVD_SCHEDULER: &str = r#"{
  "_class_name": "EulerDiscreteScheduler",
  "beta_end": 0.012,
  "beta_schedule": "scaled_linear",
  "beta_start": 0.00085,
  "interpolation_type": "linear",
  "num_train_timesteps": 1000,
  "prediction_type": "v_prediction",
  "sigma_max": 700.0,
  "sigma_min": 0.002,
  "steps_offset": 1,
  "timestep_spacing": "leading",
  "timestep_type": "continuous",
  "use_karras_sigmas": true
}"#;

/// The tiny SVD UNet of the GSD prior's tiny backend (`--backend tiny`): the real layout
/// (cross-attention in the first level, spatio-temporal blocks) at 32/64 channels, 4 frames.
/// Its cross-attention width is the tiny CLIP's projection_dim.
pub const TINY_SVD_UNET: &str = r#"{
  "_class_name": "UNetSpatioTemporalConditionModel",
  "addition_time_embed_dim": 8,
  "block_out_channels": [32, 64],
  "cross_attention_dim": 32,
  "down_block_types": ["CrossAttnDownBlockSpatioTemporal", "DownBlockSpatioTemporal"],
  "in_channels": 8,
  "layers_per_block": 1,
  "num_attention_heads": [2, 4],
  "num_frames": 4,
  "out_channels": 4,
  "projection_class_embeddings_input_dim": 24,
  "sample_size": 8,
  "transformer_layers_per_block": 1,
  "up_block_types": ["UpBlockSpatioTemporal", "CrossAttnUpBlockSpatioTemporal"]
}"#;

/// The tiny SVD VAE: two levels of 32 channels (2 pixels per latent: the real one's 8 would
/// make the decoder at the prior's resolution the one slow part of a CI step on a CPU
/// adapter).
pub const TINY_SVD_VAE: &str = r#"{
  "_class_name": "AutoencoderKLTemporalDecoder",
  "block_out_channels": [32, 32],
  "down_block_types": ["DownEncoderBlock2D", "DownEncoderBlock2D"],
  "force_upcast": true,
  "in_channels": 3,
  "latent_channels": 4,
  "layers_per_block": 1,
  "out_channels": 3,
  "sample_size": 16,
  "scaling_factor": 0.18215
}"#;

/// The tiny CLIP image encoder (one layer, 32×32 input, 32-wide embedding).
pub const TINY_CLIP: &str = r#"{
  "architectures": ["CLIPVisionModelWithProjection"],
  "hidden_act": "gelu",
  "hidden_size": 32,
  "image_size": 32,
  "intermediate_size": 64,
  "layer_norm_eps": 1e-05,
  "model_type": "clip_vision_model",
  "num_attention_heads": 2,
  "num_channels": 3,
  "num_hidden_layers": 1,
  "patch_size": 8,
  "projection_dim": 32
}"#;

/// The tiny DINO (ViTModel, two layers, patch 8, 32×32 input).
pub const TINY_DINO: &str = r#"{
  "architectures": ["ViTModel"],
  "hidden_act": "gelu",
  "hidden_size": 32,
  "image_size": 32,
  "intermediate_size": 64,
  "layer_norm_eps": 1e-12,
  "model_type": "vit",
  "num_attention_heads": 2,
  "num_channels": 3,
  "num_hidden_layers": 2,
  "patch_size": 8,
  "qkv_bias": true
}"#;

/// The tiny DPT (non-hybrid, as dpt-large, four layers all tapped, 32×32 input).
pub const TINY_DPT: &str = r#"{
  "architectures": ["DPTForDepthEstimation"],
  "add_projection": false,
  "backbone_config": null,
  "backbone_featmap_shape": null,
  "backbone_out_indices": [0, 1, 2, 3],
  "fusion_hidden_size": 16,
  "head_in_index": -1,
  "hidden_act": "gelu",
  "hidden_size": 32,
  "image_size": 32,
  "intermediate_size": 64,
  "is_hybrid": false,
  "layer_norm_eps": 1e-12,
  "model_type": "dpt",
  "neck_hidden_sizes": [16, 24, 32, 40],
  "neck_ignore_stages": [],
  "num_attention_heads": 2,
  "num_channels": 3,
  "num_hidden_layers": 4,
  "patch_size": 16,
  "qkv_bias": true,
  "readout_type": "project",
  "reassemble_factors": [4, 2, 1, 0.5],
  "use_batch_norm_in_fusion_residual": false,
  "use_bias_in_fusion_residual": null
}"#;
