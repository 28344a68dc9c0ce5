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
