# The paper's two tables on the embedded synthetic data, quick budget (2 CPU cores), under one protocol:
# every row trained and tested with seeds 0, 1, 2 on the quickstart's 80 trials split by trial (45 / 19 / 16,
# seed 0), 32 x 40 frames of p1_left and p2_left (the smallest size every backbone takes), every 4th sample a
# training item, the next 10 commands of Arm 2 as the target with the last 2 commands in the state; every
# model corrects last_command. The feed-forward rows read one step; the recurrent rows read 5 steps of the
# F-CNN row's frozen features (the same seed's best checkpoint); KF-RMLP predicts the next command only
# (horizon 1: 10 steps would make its filter's covariance 3,110 x 3,110).
#
#   python -m dlfd_lightning benchmark --config configs/benchmark/quick_synthetic.yaml
out: outputs/benchmark/quick_synthetic
seeds: [0, 1, 2]
data:
  source:
    root: data/synthetic
    views: [p1_left, p2_left]
  synthetic:
    trials: 80
    samples: [60, 90]
  frames:
    image_size: [32, 40]
  windows:
    window: 1
    sample_stride: 4
    horizon: 10
  state:
    command_history: 2
  loader:
    batch_size: 32
trainer:
  max_epochs: 3
  accelerator: auto
  devices: 1
  log_every_n_steps: 10
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: best
        monitor: val/loss
        mode: min
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args:
        filename: last
definitions:  # shared settings the rows refer to (YAML anchors); not read otherwise
  cnn: &cnn
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    head_hidden: [20]
    residual_to: last_command
    loss: l1
    optimizer: &adam
      class_path: torch.optim.Adam
      init_args:
        lr: 0.001
  recurrent: &recurrent
    hidden: [64]
    dense: [32]
    fusion:
      image_features: 30
      state_features: 25
      calibration_features: 25
    residual_to: last_command
    loss: l1
    optimizer: *adam
rows:
  - name: LeNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: lenet}}}
  - name: AlexNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: alexnet}}}
  - name: VGG19
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: vgg19}}}
    trainer: {limit_train_batches: 8}  # by far the slowest backbone: 8 batches an epoch fit the budget
  - name: ResNet18
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: resnet18}}}
  - name: GoogLeNet
    model: {class_path: dlfd_lightning.tasks.regression.CNNRegressionTask, init_args: {<<: *cnn, encoder: {backbone: googlenet}}}
  - name: F-CNN
    model:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 100.0}
  - name: F-CNN, blanked images
    blank_images: true
    model:
      class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
      init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 100.0}
  - name: LSTM
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: lstm}}
  - name: GRU
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: RNN
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: rnn}}
  - name: CNN-Ensemble
    table: recurrent
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 3
        bootstrap: trial
        member:
          class_path: dlfd_lightning.tasks.regression.CNNRegressionTask
          init_args: {<<: *cnn, encoder: {backbone: fcnn, kwargs: {widths: [16, 32, 64], spatial_softmax: true}}, cross_weight: 100.0}
  - name: GRU-Ensemble
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5}}
    model:
      class_path: dlfd_lightning.tasks.ensemble.EnsembleTask
      init_args:
        members: 3
        bootstrap: trial
        member: {class_path: dlfd_lightning.tasks.sequence.RecurrentTask, init_args: {<<: *recurrent, head: gru}}
  - name: KF-RMLP
    table: recurrent
    encoder: F-CNN
    data: {windows: {window: 5, horizon: 1}}
    model:
      class_path: dlfd_lightning.tasks.kf_rmlp.KFRMLPTask
      init_args: {hidden_sizes: [20], fusion: {image_features: 30, state_features: 25, calibration_features: 25}, filter: {anneal_steps: 300}, residual_to: last_command}
