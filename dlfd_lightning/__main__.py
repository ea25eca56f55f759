"""``python -m dlfd_lightning``."""

from dlfd_lightning.main import main

main()
