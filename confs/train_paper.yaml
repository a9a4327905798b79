# RenderNet distillation at the paper's scale: 30 epochs of 80,000 pairs, batch 24, 640 x 480, on ScanNet
# exports (SensReader layout under data.scannet_dir), over hloc_rendernet.train.default_conf (this file sets only
# what differs from it; the loss is the default, the paper's cell loss). The paper trains with Adam; its learning
# rate is not given in what we have, so the default 1e-4 (Adam's usual rate for fine-tuning a ResNet) is used.
# Validation: the last 10 scenes (sorted names) are held out; set val_scenes to ScanNet's official val split.
# Fine-tuning on the test database before testing, as the paper does: --finetune /path/to/InLoc with
# finetune.global_model_path = the database's global model (.npz of extract_global).
data:
  scannet_dir: datasets/scannet
  image_size: [640, 480]
  frame_step: 10           # ScanNet runs at 30 Hz: every 10th frame
  neighbour_pool: 10
  val_num_scenes: 10
teachers:
  local: {max_keypoints: 4096}
  global: {fit_max_frames: 20000}
train:
  epochs: 30
  pairs_per_epoch: 80000
  batch_size: 24
  val_pairs: 960
  checkpoint_every: 500
cache: {max_frames: 2048}  # ~6 MB a frame at 640 x 480 (+ the renderer's cache): ~15-20 GB
finetune:
  max_distance: 5.0
  val_frame_every: 20
  epochs: 5
  pairs_per_epoch: 8000
