# The paper's shapes: DINO ViT-S/16 (timm) + CLIP ViT-B/16 (open_clip), frozen.
# Here it is built with random init (no weights are reachable); pass --pretrained to load real ones.
name: sea-base
seed: 0
image_size: 224
freeze_backbones: true
pretrained: {dino: "", clip: ""}   # e.g. dino: vit_small_patch16_224.dino, clip: laion2b_s34b_b88k (or file paths)
preprocess:
  resize: bilinear
  mean: [0.485, 0.456, 0.406]
  std: [0.229, 0.224, 0.225]
text:
  tokenizer: clip              # CLIP's BPE (49,408 ids) from open_clip's bundled vocabulary
  context_length: 77
  vocab_size: 49408
model:
  dino: {timm_name: vit_small_patch16_224, patch_size: 16, width: 384, layers: 12, heads: 6}
  clip:
    open_clip_name: ViT-B-16
    patch_size: 16
    mean: [0.48145466, 0.4578275, 0.40821073]
    std: [0.26862954, 0.26130258, 0.27577711]
  fusion_dim: 384
  fusion_heads: 6
  fusion_layers: 1
loss:
  recipe: locate               # LOCATE's weak supervision (see tiny.yaml and models/README.md)
  cam_scale: 10.0
  cam_top: 0.25
  cam_threshold: 0.6
  descriptors: stem            # clustered and pooled under stop-gradient: the patch embedding's outputs
  saliency: attention          # picks the part cluster: the SEF [CLS] attention, or object_cam
  clusters: 3
  part_threshold: 0.6          # LOCATE's values, for pretrained backbones (tiny.yaml: from scratch)
  prototype_margin: 0.5
  prototype_after_epochs: 1
  alpha: 0.2
  con_eps: 1.0e-6
  con_temperature: 0.07
  weights: {action: 1.0, object: 1.0, exo_cam: 1.0, ego_cam: 1.0, cos: 1.0, concentration: 0.5, con: 0.0, map: 0.0}
train:
  split: Seen
  epochs: 20
  batch_size: 16
  exo_per_ego: 3               # LOCATE's
  optimizer: sgd               # the paper: SGD, lr 1e-3, weight decay 5e-4, batch 16, 20 epochs
  lr: 1.0e-3
  weight_decay: 5.0e-4
  momentum: 0.0                # the paper names none (an addition if set)
  warmup_steps: 0
  schedule: constant           # the paper names no schedule ("cosine" is an addition)
  clip_grad_norm: 0.0          # off, as in the paper (an addition if > 0)
  threads: 2
beta: 0.5
