# The seed paper's baseline network (a timm ResNet-18 encoder-decoder, random init) fine-tuned on warp patches
# of two of the KITTI frames in ../shared/data (beside the clone; paths here are relative to this file), validated on the third. A small CPU run: a few minutes.
#   .venv/bin/patchwrap finetune finetune/configs/baseline_kitti_warp.yaml
model:
  factory: patchwrap.adapters.baseline:BaselineDepthNet   # module:callable that builds the family's model
  kwargs: {encoder: resnet18}
  adapter: baseline                             # a registered adapter (patchwrap adapters)
  # checkpoint: weights/start.safetensors       # a local file, loaded through the adapter
data:
  train: {kind: manifest, path: ../../../shared/data/kitti_raw, indices: [0, 1]}
  val: {kind: manifest, path: ../../../shared/data/kitti_raw, indices: [2]}
patches:
  method: warp            # warp | crop | full
  size: [128, 192]        # h, w as the network sees them (no resize follows)
  patches_per_image: 16
  padding: 0.1            # the layout's margin: up to 10% of a patch may leave the image (invalid there)
  max_roll_deg: 5.0       # roll about the optical axis, composed into the patch rotation
loss: {name: silog}       # alpha 10, lambda 0.85 (auto: the family's own loss)
optimizer: {name: adam, lr_encoder: 1.0e-3, lr_decoder: 1.0e-3}
schedule: {name: poly, power: 0.9}
epochs: 8
batch_size: 4
precision: fp32           # bf16 on CPU or GPU, fp16 (loss scaling) on GPU
validation: {metric: abs_rel}
out_dir: ../../outputs/finetune/baseline_kitti_warp
