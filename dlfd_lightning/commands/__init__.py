"""The package's own subcommands of ``python -m dlfd_lightning``, one module each: its parser and its run."""
