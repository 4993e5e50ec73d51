# The fine-tuning comparison (paper §3.4) on a real Sentinel-1 <-> Sentinel-2 split, arm B: from random
# initialisation, every parameter trains, on all 42 Volkov Los Angeles pairs with a residual estimate, the same
# 12 minutes (no staged pre-training).
#   ufm-coreg train --config experiments/configs/structure/ft_s1s2_volkov_scratch.yaml --threads 1
# Compare with ft_s1s2_volkov_tenth.yaml (same budget, 1/10 of the pairs, from the stage-2 export).
stage: 3
model:
  preset: tiny
  overrides: {input_features: structure}
schedule: {pairs: [optical-sar], extra: [generic_ffn, backbone, fine, other]}
data:
  crop: 192
  batch_size: 4
  fraction: 1.0
  holdout: scene-disjoint
  sources: [{name: volkov-s2-s1, kind: volkov, flags: [consistent, agree_only]}]
augment: {rel_rotation_deg: 5, rel_rotation_wide_deg: 20, rel_rotation_wide_prob: 0.25, rel_scale: 0.1,
          rel_shift_px: 24, mask_prob: 0.5, mask_fraction: [0.2, 0.4]}
loss: {alpha: 1.0, beta: 1.0, coarse_balance: balanced, weighting: detached, max_fine_per_pair: 128}
optim: {lr: 1.0e-3, betas: [0.9, 0.98], weight_decay: 0.01, warmup_steps: 100, schedule: cosine, total_steps: auto,
        grad_clip: 1.0}
run:
  seed: 3
  threads: 1
  max_minutes: 12
  log_every: 10
  checkpoint_every_steps: 100
  out: runs/ft-structure-volkov-scratch
  resume: runs/ft-structure-volkov-scratch/resume.pt
  export: runs/ft-structure-volkov-scratch/weights.pt
validation: {every_steps: 100000, sets: [scene-disjoint], categories: ["S1-S2 (Volkov Texas)"], limit: 2, max_size: 320}
