# The fine-tuning comparison (paper §3.4) on a real Sentinel-1 <-> Sentinel-2 split, arm A: from the
# structure stage-2 export, only the optical, SAR and optical-SAR assistants train, on 1/10 of the Volkov
# Los Angeles pairs with a residual estimate (4 of 42; Texas is the scene-disjoint validation), 12 minutes.
#   ufm-coreg train --config experiments/configs/structure/ft_s1s2_volkov_tenth.yaml --threads 1
# Compare with ft_s1s2_volkov_scratch.yaml (same budget, all 42 pairs, no staged pre-training):
#   ufm-coreg evaluate --set scene-disjoint --categories "S1-S2 (Volkov Texas)" --matchers ufm-net --weights <export> ...
stage: finetune
model:
  init: runs/structure/stage2.pt
schedule: {modalities: [optical, sar], pairs: [optical-sar]}
data:
  crop: 192
  batch_size: 4
  fraction: 0.1
  holdout: scene-disjoint
  sources: [{name: volkov-s2-s1, kind: volkov, flags: [consistent, agree_only]}]
augment: {rel_rotation_deg: 5, rel_rotation_wide_deg: 20, rel_rotation_wide_prob: 0.25, rel_scale: 0.1,
          rel_shift_px: 24, mask_prob: 0.5, mask_fraction: [0.2, 0.4]}
loss: {alpha: 1.0, beta: 1.0, coarse_balance: balanced, weighting: detached, max_fine_per_pair: 128}
optim: {lr: 5.0e-4, betas: [0.9, 0.98], weight_decay: 0.01, warmup_steps: 50, schedule: cosine, total_steps: auto,
        grad_clip: 1.0}
run:
  seed: 3
  threads: 1
  max_minutes: 12
  log_every: 10
  checkpoint_every_steps: 100
  out: runs/ft-structure-volkov-tenth
  resume: runs/ft-structure-volkov-tenth/resume.pt
  export: runs/ft-structure-volkov-tenth/weights.pt
validation: {every_steps: 100000, sets: [scene-disjoint], categories: ["S1-S2 (Volkov Texas)"], limit: 2, max_size: 320}
