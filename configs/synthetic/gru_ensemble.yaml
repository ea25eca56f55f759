# Bagged GRU heads on the quickstart's synthetic data: the paper's GRU ensemble, 5 members, bootstrap by trial.
#
# Each member is the GRU of configs/synthetic/gru.yaml on the frozen features of the quickstart F-CNN; member k
# trains on a resample of the 45 training trials drawn with replacement (seed k), one member after another.
# The prediction is the members' mean; their spread (std of the members' poses) is the confidence band,
# calibrated on the validation trials (split conformal, one factor per horizon step and pose element) and
# written as ensemble/ensemble-calibrated.ckpt. The test prints the ensemble beside the three baselines, the
# band raw and calibrated (cover95 = % of test positions inside the 95% band, width_mm, nll), and the error
# of the ensembles of the first 1..5 members (test_metrics_by_size.json, test_error_by_size.png).
# A killed run resumes where it stopped: run the same command again (finished members are loaded, the member
# it was on resumes from its last.ckpt).
# Measured (2 CPU cores, after the quickstart, the cores shared with another training run throughout):
# 19 min 56 s for the five members, the calibration and the tables; alone on the cores expect about half.
# On 0.8's synthetic data (the set-point's tremor then drifted, b = 0.9, and the state had no commands):
# test mean position error 0.01484 mm vs last_command 0.01485, a tie at the next command; the calibrated band
# held 92.1% of the test positions (raw 10.3%), width 0.048 mm. Not re-measured on 0.9's data.
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml
#   python -m dlfd_lightning fit --config configs/synthetic/gru_ensemble.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt
#   python -m dlfd_lightning predict --config configs/synthetic/gru_ensemble.yaml \
#       --data.frames.encoder_ckpt outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt \
#       --ckpt_path outputs/synthetic/gru_ensemble/ensemble/ensemble-calibrated.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 10
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/synthetic/gru_ensemble
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best  # the best validation epoch's weights, under one name
        monitor: val/model/AE
        mode: min
    # the newest weights, rewritten at every epoch's end: what a killed run resumes from (since Lightning
    # 2.6, save_last copies the best checkpoint, not the newest)
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
model:
  class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
  init_args:
    members: 5
    bootstrap: trial
    member:
      class_path: dlfd_lightning.tasks.sequence.RecurrentTask
      init_args:
        head: gru
        hidden: [150, 100]
        dense: [50, 40]
        fusion:
          image_features: 30
          state_features: 25
          calibration_features: 25
        optimizer:
          class_path: torch.optim.Adam
          init_args:
            lr: 0.001
data:
  source:
    root: data/synthetic
    views: [p1_left, p2_left]
  synthetic:
    trials: 80
    samples: [60, 90]
  frames:
    image_size: [61, 78]
  windows:
    window: 10
    sample_stride: 2
  state:  # the quickstart's, whose features (and fusion) this model reads
    include_velocity: true
    command_history: 3
  loader:
    batch_size: 32
