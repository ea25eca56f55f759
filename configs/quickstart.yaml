# Quickstart: a small F-CNN on embedded synthetic needle-insertion data, on 2 CPU cores in a few minutes.
#
# On first use the data module writes 80 synthetic trials (the d-lfd layout: Data.mat, six camera videos,
# calibration) to data/synthetic, decodes two views into the frame cache, trains, and prints the best
# checkpoint's validation and test tables beside the persistence, constant-velocity and last-command
# baselines. The model corrects the last-command baseline (its output layer starts at zero) from the images
# and the robot state (Arm 2's pose, its last step and the last 3 commands sent: what the rule builds on);
# its loss is the mean absolute error of that correction. The set-point's tremor is white, so the last
# command carries a jump that the next one does not repeat; the state tells the jump from the controller's
# pull only together with where the mark is, which the images show (dlfd_lightning.data.synthetic.dataset).
# Measured (2-core AMD EPYC, AVX2, no GPU; from an empty data folder and cache): 4 min 5 s, the best epoch
# 0.01843 / 0.01834 mm on validation / test against last_command's 0.02084 / 0.02081 (11.6% and 11.9%
# below; the blanked images 10.3% and 10.8%). Over the next 10 commands: --data.windows.horizon 10 (the
# tables then show steps 1, 5 and 10, and test_error_by_horizon.png every step). The synthetic configs that
# read this model's features (configs/synthetic/) set the same state.
# Every sample is a training item (the tremor makes neighbouring samples' labels independent); 5 epochs at
# 3e-3: the validation error stops improving after about 6. The red-cross track g
# of Data.mat is an auxiliary target (cross_weight; its positions spread about 0.05 in [-1, 1] units, so a
# weight of 100 puts its loss on the scale of the pose loss): it teaches the encoder where the cross is.
#
#   python -m dlfd_lightning fit --config configs/quickstart.yaml
#   python -m dlfd_lightning test --config configs/quickstart.yaml --ckpt_path outputs/quickstart/lightning_logs/version_0/checkpoints/best.ckpt
seed_everything: 0
test_after_fit: true
trainer:
  max_epochs: 5
  accelerator: cpu
  devices: 1
  log_every_n_steps: 10
  default_root_dir: outputs/quickstart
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
  class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
  init_args:
    encoder:
      backbone: fcnn
      kwargs:
        widths: [16, 32, 64]
        spatial_softmax: true
    cross_weight: 100.0
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [20]
    residual_to: last_command
    loss: l1
    optimizer:
      class_path: torch.optim.Adam
      init_args:
        lr: 0.003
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
    window: 1
    sample_stride: 1
  state:
    include_velocity: true
    command_history: 3
  loader:
    batch_size: 32
