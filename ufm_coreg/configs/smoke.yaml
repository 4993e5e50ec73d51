# Quick smoke run (under 10 minutes on 2 CPU cores): a short stage 1 of the tiny model on a little
# optical data. Shows that training works end to end (losses fall, validation MMA rises over the
# untrained network); the result is not a useful matcher.
#   ufm-coreg train --stage 1 --config smoke --out runs/smoke --no-resume
# Validation uses a lenient coarse threshold (0.05) because a young network's confidences are low.
stage: 1
model:
  preset: tiny
data:
  crop: 128
  batch_size: 4
  sources:
    - {kind: srif, categories: [Optical-Optical], split: train, weight: 2}
    - {kind: srif, categories: [Optical-SAR, Optical-Infrared, Optical-Depth, Optical-Map], split: train, use: a}
    - {kind: images, paths: [rasterio/RGB.byte.tif], modality: optical, zero_is_nodata: true}
    - {kind: images, paths: [arosics_s2/*.jp2], modality: optical, zero_is_nodata: true}
augment: {mask_prob: 0.5, rel_shift_px: 16}
loss: {max_fine_per_pair: 96}
optim: {lr: 1.0e-3, warmup_steps: 20, total_steps: 600}
run:
  max_minutes: 8
  out: runs/smoke
  log_every: 5
  checkpoint_every_steps: 50
  resume: runs/smoke/resume.pt
validation:
  every_steps: 0
  at_start: true
  sets: [srif-product]
  categories: [Optical-Optical, Optical-Map, Optical-Infrared]
  limit: 3
  max_size: 256
  threshold: 0.05
