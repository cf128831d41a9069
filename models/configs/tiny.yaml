# sea-tiny: small ViTs trained from scratch on the synthetic AGD20K-layout data.
# Shipped in the repo as the server's default model (fp32, well under 25 MB).
name: sea-tiny
seed: 0
image_size: 128
freeze_backbones: false        # random-init backbones must learn; see `base` for the paper's frozen setup
pretrained: {dino: "", clip: ""}
preprocess:
  resize: bilinear             # whole image to image_size x image_size, aspect not kept (AGD20K protocol)
  mean: [0.485, 0.456, 0.406]
  std: [0.229, 0.224, 0.225]
text:
  tokenizer: words             # a small word-level vocabulary built from the captions
  context_length: 16
  vocab_size: 0                # filled in from the built tokenizer
model:
  dino: {timm_name: vit_small_patch16_224, patch_size: 16, width: 96, layers: 4, heads: 3}
  clip:
    vision_width: 96
    vision_layers: 4
    vision_heads: 3
    patch_size: 16
    embed_dim: 64
    text_width: 64
    text_layers: 2
    text_heads: 2
    mean: [0.48145466, 0.4578275, 0.40821073]
    std: [0.26862954, 0.26130258, 0.27577711]
  conv_stem: true               # early-convolution patch embedding (trains from scratch far faster)
  fusion_dim: 96
  fusion_heads: 3
  fusion_layers: 1
loss:
  # `locate`: LOCATE's weak supervision (image-level labels, exocentric views; no masks, no
  # points; sea/train.py `locate_losses`). `paper`: the losses as the paper's prose gives
  # them (0.2.0's recipe, which does not localise here; models/README.md).
  recipe: locate
  cam_scale: 10.0              # CAM logits: scale x mean of the top `cam_top` share of patches
  cam_top: 0.25
  cam_threshold: 0.6           # exocentric CAM region clustered for the part prototype (LOCATE's)
  descriptors: stem            # clustered and pooled under stop-gradient: the patch embedding's outputs
  saliency: attention          # picks the part cluster: the SEF [CLS] attention, or object_cam
  clusters: 3                  # k-means clusters: hand, part, rest (LOCATE's)
  part_threshold: 0.0          # LOCATE's 0.6 gates every image out here (part scores 0.38-0.45 from epoch 2)
  prototype_margin: 0.0        # LOCATE's 0.5 is met by any object-wide map here (measured: the loss stays 0)
  prototype_after_epochs: 1    # the prototype loss waits for the CAMs to form (LOCATE's warm-up)
  alpha: 0.2                   # `paper`: L_cos margin
  con_eps: 1.0e-6              # `paper`: L_con epsilon
  con_temperature: 0.07
  # `map` is a dense per-pixel loss the paper does not have; with `--set loss.recipe=paper
  # --set loss.weights.map=1.0` it trains the labelled dense-supervision variant (synthetic
  # data has training masks, AGD20K has none).
  weights: {action: 1.0, object: 1.0, exo_cam: 1.0, ego_cam: 1.0, cos: 3.0, concentration: 1.0, con: 0.2, map: 0.0}
train:
  split: Seen
  epochs: 12                   # 0.6.0 (0.5.0: 10; 0.3.0, 0.4.0: 5): the object head needs them (models/README.md)
  batch_size: 32
  exo_per_ego: 3               # LOCATE's three exocentric images per egocentric one
  optimizer: adamw             # from scratch; the paper's SGD 1e-3 is for frozen pretrained backbones
  lr: 1.0e-3
  weight_decay: 0.05
  warmup_steps: 100
  schedule: cosine             # additions to the paper's recipe, needed from scratch:
  clip_grad_norm: 1.0          #   warm-up, cosine decay, gradient clipping
  momentum: 0.0                # (SGD only)
  threads: 1                   # make model trains two at a time on 2 cores
beta: 0.5
