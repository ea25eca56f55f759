"""Draw the package's layers: ``docs/architecture.png`` and the layer section of ``docs/architecture.md``.

Both come from :data:`dlfd_lightning.core.layers.LAYERS` and the real import graph, so they cannot drift from
the code; ``tests/test_layers.py`` fails when the doc's section is not what this script writes.

    python docs/make_architecture.py
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

from dlfd_lightning.core.layers import LAYERS, import_graph, layer_graph, package_root

DOCS = Path(__file__).resolve().parent
BEGIN, END = "<!-- layers: begin (python docs/make_architecture.py) -->", "<!-- layers: end -->"


def _where(modules: tuple[str, ...]) -> str:
    return ", ".join(f"`dlfd_lightning/{m}/`" if (package_root() / m).is_dir() else f"`{m}.py`" for m in modules)


def layer_section(graph: Mapping[str, set[str]]) -> str:
    """The markdown of every layer, lowest first: where it lives, what it owns, which layers it imports."""
    edges = layer_graph(graph)
    blocks = [BEGIN]
    for index, layer in enumerate(LAYERS):
        below = [other.name for other in LAYERS[:index]]
        used = [name for name in below if name in edges[layer.name]]
        rooms = "".join(
            f"- `dlfd_lightning/{layer.modules[0]}/{room}/`: {job}\n" for room, job in sorted(layer.rooms.items())
        )
        blocks.append(
            f"### {index + 1}. {layer.name}: {_where(layer.modules)}\n\n{layer.owns}\n\n"
            + (f"{rooms}\n" if rooms else "")
            + f"May import: {', '.join(below) or 'nothing of the package'}. Imports today: "
            f"{', '.join(used) or 'nothing of the package'}."
        )
    blocks.append(END)
    return "\n\n".join(blocks)


def draw(graph: Mapping[str, set[str]], path: Path) -> None:
    """The layers as floors, lowest at the bottom, an arrow for each pair of layers that import, with its count."""
    edges = layer_graph(graph)
    n = len(LAYERS)
    fig, ax = plt.subplots(figsize=(11, 0.62 * n + 1.2))
    width, height, gap = 3.2, 0.42, 0.62
    y = {layer.name: i * gap for i, layer in enumerate(LAYERS)}
    for layer in LAYERS:
        box = FancyBboxPatch((0, y[layer.name]), width, height, boxstyle="round,pad=0.02", fc="#dce8f5", ec="#3a6ea5")
        ax.add_patch(box)
        ax.text(width / 2, y[layer.name] + height / 2, layer.name, ha="center", va="center", fontsize=11)
        ax.text(width + 0.15, y[layer.name] + height / 2, _where(layer.modules).replace("`", ""), va="center",
                fontsize=8, color="#444")  # fmt: skip
    # arrows on the left, one lane per source layer, from a layer down to each layer it imports
    for i, layer in enumerate(LAYERS):
        for target, count in edges[layer.name].items():
            lane = -0.25 - 0.22 * i
            start = (lane, y[layer.name] + height * 0.5)
            end = (lane, y[target] + height * 0.5)
            ax.add_patch(FancyArrowPatch(start, end, arrowstyle="-|>", mutation_scale=8, lw=0.8,
                                         color=plt.cm.tab20(i % 20)))  # fmt: skip
            ax.plot([lane, 0], [end[1], end[1]], lw=0.4, color=plt.cm.tab20(i % 20))
            ax.text(lane - 0.02, end[1] + 0.05, str(count), fontsize=6, ha="right", color=plt.cm.tab20(i % 20))
    ax.set_xlim(-0.45 - 0.22 * n, width + 4.2)
    ax.set_ylim(-0.3, n * gap + 0.1)
    ax.axis("off")
    ax.set_title("dlfd_lightning: layers, lowest first; an arrow = imports from (count = module imports)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main() -> None:
    """Rewrite the layer section of architecture.md and the PNG."""
    graph = import_graph(package_root())
    doc_path = DOCS / "architecture.md"
    doc = doc_path.read_text()
    start, end = doc.index(BEGIN), doc.index(END) + len(END)
    doc_path.write_text(doc[:start] + layer_section(graph) + doc[end:])
    draw(graph, DOCS / "architecture.png")
    print(f"wrote {doc_path} and {DOCS / 'architecture.png'}")


if __name__ == "__main__":
    main()
