"""The zoo's entries: one :class:`Weights` record per trained model, with its file's sha256 and figures."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Final

from dlfd_lightning.evaluation.metrics import step_key

WEIGHTS_FILE: Final = "weights.safetensors"
"""The name of every entry's weights file in its folder."""


@dataclass(frozen=True)
class Weights:
    """One zoo entry: where its weights are, what they are for, and what they scored.

    Attributes:
        name: ``arch_dataset_views``, the name :func:`load_pretrained` takes; the entry's folder.
        sha256: hex digest of the weights file; loading refuses other bytes.
        task_class: the task that wrote them (``module.Class``).
        views: the camera views it reads, in its order.
        window: steps per window.
        image_size: (height, width) of its frames.
        horizon: future commands it predicts.
        data: the data and split it was trained on.
        figures: its mean position error (mm) and the baselines' on validation and test, by the names the
            tables log (``val/model/pos_mm``, ``test/last_command/pos_mm@25``, ...).
        url: where to download the file when the zoo folder lacks it (None: shipped only).
        encoder: for a model of cached features, the zoo entry whose image encoder wrote them (its frames go
            through that encoder first: ``--data.frames.encoder_ckpt zoo:<encoder>``, :meth:`Policy.from_pretrained`).
    """

    name: str
    sha256: str
    task_class: str
    views: tuple[str, ...]
    window: int
    image_size: tuple[int, int]
    horizon: int
    data: str
    figures: Mapping[str, float] = field(default_factory=dict)
    url: str | None = None
    encoder: str | None = None

    @property
    def file(self) -> str:
        """The weights' path inside the zoo folder (and the download cache): ``<name>/weights.safetensors``."""
        return f"{self.name}/{WEIGHTS_FILE}"


def pos_mm_figures(steps: Sequence[int], **tables: Sequence[float]) -> dict[str, float]:
    """An entry's figures by the names the tables log, from ``<stage>_<predictor>=(value at each step)``.

    ``pos_mm_figures((1, 25), val_model=(0.0116, 0.82))`` is ``{"val/model/pos_mm": 0.0116,
    "val/model/pos_mm@25": 0.82}``: the mean position error (mm) of a predictor on validation or test.
    """
    figures = {}
    for key, values in tables.items():
        stage, _, predictor = key.partition("_")
        for step, value in zip(steps, values, strict=True):
            figures[f"{stage}/{predictor}/{step_key('pos_mm', step)}"] = float(value)
    return figures


REGISTRY: Final[dict[str, Weights]] = {
    w.name: w
    for w in (
        Weights(
            name="fcnn_synthetic_p1p2",
            sha256="86373d293149980827bee071ebdf22588a22c8c769e4b50ab0a5b9dd90594d63",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p2_left"),
            window=1,
            image_size=(61, 78),
            horizon=1,
            data="configs/quickstart.yaml's 80 synthetic trials (seed 0), split by trial: 45 train, 19 val, 16 test",
            figures=pos_mm_figures(
                (1,),
                val_model=(0.01843,),
                val_last_command=(0.02084,),
                test_model=(0.01834,),
                test_last_command=(0.02081,),
            ),
        ),
        Weights(
            name="fcnn_synthetic_p1p2_h10",
            sha256="4fbe7d564055be742ecaeb6d74f7c8b03a0b3b50bd4b6d52ec051f66a21e6a97",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p2_left"),
            window=1,
            image_size=(61, 78),
            horizon=10,
            data="configs/quickstart.yaml's 80 synthetic trials over 10 steps",
            figures=pos_mm_figures(
                (1, 10),
                val_model=(0.01903, 0.09070),
                val_last_command=(0.02084, 0.1483),
                test_model=(0.01904, 0.08321),
                test_last_command=(0.02081, 0.1363),
            ),
        ),
        Weights(
            name="fcnn_dlfd_p1",
            sha256="63365041027cc80cf09cc5e83ea33f4795b194db853fabb8f72a27adaac0c508",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left",),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on p1_left",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01163, 0.2544, 0.8166),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01201, 0.2245, 0.8331),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="fcnn_dlfd_p1pair",
            sha256="8314e20c7586eb231357673092ff3f1826b9221457811641bd3457700dc7f46a",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p1_right"),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on the P1 pair",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01154, 0.2533, 0.8121),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01196, 0.2230, 0.8280),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="fcnn_dlfd_4views",
            sha256="b21c917d9a14695315a79bfa01bf219d8d72e19720f604fed6352020e34248b6",
            task_class="dlfd_lightning.tasks.regression.CNNRegressionTask",
            views=("p1_left", "p1_right", "p2_left", "p2_right"),
            window=2,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best.yaml on 4 views",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01163, 0.2536, 0.8209),
                val_last_command=(0.01184, 0.2700, 0.9037),
                test_model=(0.01197, 0.2226, 0.8178),
                test_last_command=(0.01240, 0.2373, 0.9331),
            ),
        ),
        Weights(
            name="gru_dlfd_p1",
            sha256="89fa46022a78b53401031a698427f09184a54cae1849e04ce344b70d69202c66",
            task_class="dlfd_lightning.tasks.sequence.RecurrentTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best_gru.yaml",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01255, 0.2552, 0.8075),
                val_last_command=(0.01283, 0.2663, 0.8872),
                test_model=(0.01227, 0.2205, 0.8180),
                test_last_command=(0.01259, 0.2318, 0.9110),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="gru_ensemble_dlfd_p1",
            sha256="3c878731942a72519fe9daf23b73fda5ceb6258349d13588415d30e3f3cb778e",
            task_class="dlfd_lightning.tasks.ensemble.EnsembleTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-40 (train, resampled per member), 41-45 (validation), 46-50 (test)",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.01258, 0.2540, 0.8028),
                val_last_command=(0.01283, 0.2663, 0.8872),
                test_model=(0.01225, 0.2196, 0.8164),
                test_last_command=(0.01259, 0.2318, 0.9110),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="dense_ensemble_dlfd_p1",
            sha256="70df431002c80f6df19747518d38ed0d9628460d2a136214bb14a0766364dcc0",
            task_class="dlfd_lightning.tasks.ensemble.EnsembleTask",
            views=("p1_left",),
            window=25,
            image_size=(61, 78),
            horizon=25,
            data="d-lfd trials 1-45 (train, resampled per member), 46-50 (validation: early stopping, the band, the "
            "online rule adapt_offset_gate), no test split: scored out of fold by cv --scheme forward; "
            "zoo/dense_ensemble_dlfd_p1/config.yaml",
            figures=pos_mm_figures(
                (1, 10, 25),
                val_model=(0.011046, 0.19636, 0.66192),
                val_last_command=(0.011914, 0.23546, 0.92111),
            ),
            encoder="fcnn_dlfd_p1",
        ),
        Weights(
            name="kf_rmlp_dlfd_p1",
            sha256="9f7d6c6718eb04c1ddaf0d46963c2938ce7121b3b121bb637d0f73934d4b8ecf",
            task_class="dlfd_lightning.tasks.kf_rmlp.KFRMLPTask",
            views=("p1_left",),
            window=10,
            image_size=(61, 78),
            horizon=1,
            data="d-lfd trials 1-40 (train), 41-45 (validation), 46-50 (test); configs/dlfd/best_kf_rmlp.yaml",
            figures=pos_mm_figures(
                (1,),
                val_model=(0.011832,),
                val_last_command=(0.011835,),
                test_model=(0.012311,),
                test_last_command=(0.012402,),
            ),
            encoder="fcnn_dlfd_p1",
        ),
    )
}
"""Every zoo entry by name: the one place entries are listed."""
