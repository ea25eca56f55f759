"""The model zoo's files: one folder per entry (weights.safetensors, README.md, config.yaml).

Installed as the package data of ``dlfd_lightning.zoo_files``; the registry is :mod:`dlfd_lightning.io.zoo`.
"""
