# RenderImageNet (the paper's ablation baseline: RenderNet's input -> a synthesised image, on which XFeat then
# runs), trained by the same script as RenderNet, CPU-sized:
#   python -m hloc_rendernet.train --conf confs/train_render_image_cpu.yaml --output outputs/train_render_image
# Same data, pairs, stages and checkpoints as confs/train_cpu.yaml (pretraining on the `demo` preset's generated
# ScanNet-layout sequences, scene0001_00 held out for the validation loss; add `--finetune datasets/demo` to
# fine-tune on the demo database's cutouts). The checkpoints are for build_virtual_db --mode render_image.
# Loss: L1 between the synthesised and the real target image over all pixels + feature_weight x the masked L2
# between XFeat's dense maps of the synthesised and of the real image (see hloc_rendernet/train_losses.py).
# 2 epochs x 100 steps of batch 2 at 320 x 240 (network size 320 x 224): 1.5 - 4 s a step on one (shared) core.
seed: 0
data:
  scannet_dir: datasets/demo/scannet
  synthetic: {preset: demo, seed: 0}
  image_size: [320, 240]
  num_sources: 4
  frame_window: 6          # frames are ~0.3 m apart
  max_distance: 1.5
  min_cos: 0.5
  neighbour_pool: 8
  val_split: scenes
  val_num_scenes: 1
teachers:
  local: {name: xfeat, max_keypoints: 1024, detection_threshold: 0.05}
  global: {name: gem, model_path: null, fit_max_frames: 2000}   # named in the checkpoints, as for RenderNet
model:
  architecture: render_image
  channels: 32             # at full resolution; min(32 * 2^l, max_channels) at level l
  levels: 3                # U-Net down to 1/8, where F_p enters (0: the plain 3-conv network)
  max_channels: 128
loss: {image_weight: 1.0, feature_weight: 0.1, mask_dilation: 1, normalize_local: true}
train:
  epochs: 2
  pairs_per_epoch: 200
  batch_size: 2
  lr: 1.0e-3
  val_pairs: 16
  checkpoint_every: 50
  device: auto
  amp: true
cache: {max_frames: 128}
finetune:
  dataset_dir: null
  global_model_path: null  # the database's gem .npz: only named in the checkpoint for RenderImageNet
  max_distance: 3.0
  min_cos: 0.5
  val_frame_every: 10
  epochs: 1
  pairs_per_epoch: 200
