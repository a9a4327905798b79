# RenderNet distillation at the paper's scale: 30 epochs of 80,000 pairs, batch 24, 640 x 480, on ScanNet
# exports (SensReader layout under data.scannet_dir). The paper trains with Adam; its learning rate is not
# given in what we have, so 1e-4 (Adam's usual rate for fine-tuning a ResNet) is used: to tune.
# Validation: the last 10 scenes (sorted names) are held out; set val_scenes to ScanNet's official val split.
# Fine-tuning on the test database before testing, as the paper does: --finetune /path/to/InLoc with
# finetune.global_model_path = the database's global model (.npz of extract_global).
seed: 0
data:
  scannet_dir: datasets/scannet
  image_size: [640, 480]
  frame_step: 10           # ScanNet runs at 30 Hz: every 10th frame
  num_sources: 4
  frame_window: 10
  max_distance: 1.5
  min_cos: 0.5
  neighbour_pool: 10
  val_split: scenes
  val_num_scenes: 10
teachers:
  local: {name: xfeat, max_keypoints: 4096, detection_threshold: 0.05}
  global: {name: gem, model_path: null, fit_max_frames: 20000}
loss: {global_weight: 1.0, local_weight: 1.0, mask_dilation: 1, normalize_local: true, local_at: cells}  # the paper's
train:
  epochs: 30
  pairs_per_epoch: 80000
  batch_size: 24
  lr: 1.0e-4
  val_pairs: 960
  checkpoint_every: 500
  device: auto
  amp: true
cache: {max_frames: 2048}  # ~6 MB a frame at 640 x 480 (+ the renderer's cache): ~15-20 GB
finetune:
  dataset_dir: null
  global_model_path: null
  max_distance: 5.0
  min_cos: 0.5
  val_frame_every: 20
  epochs: 5
  pairs_per_epoch: 8000
