"""The state, the frames and the data sources read without torch: what a deployment of an exported model needs."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.slow
def test_the_inputs_of_a_window_are_built_without_importing_torch() -> None:
    modules = ["dlfd_lightning.data.state", "dlfd_lightning.data.frames", "dlfd_lightning.data.sources"]
    code = (
        f"import sys; import {', '.join(modules)}; print(sorted(m for m in ('torch', 'lightning') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"
