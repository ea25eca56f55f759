"""dlfd_lightning: deep robot learning from demonstrations with PyTorch Lightning.

The model zoo of the da Vinci needle-insertion study: per-frame CNN encoders, recurrent heads, an
extended-Kalman-filter trained recurrent MLP and bagging ensembles, with an honest evaluation protocol.
"""

__version__ = "0.1.0"
