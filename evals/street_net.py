"""The street-world reproduction's network and the bundled demo weights' location.

Shared by ``patchwrap.evals.reproduce`` (which trains and bundles it) and ``patchwrap.evals.demo`` (which
runs it), so that neither imports the other.
"""

from __future__ import annotations

from pathlib import Path

from patchwrap.adapters.baseline import BaselineDepthNet

__all__ = ["SMALL_NET", "small_net", "DEMO_MODEL"]

#: The reproduction's network: the paper's baseline design with a small ResNet (fits the 15 MB demo budget in fp16).
SMALL_NET = {"encoder": "resnet10t", "decoder_channels": (128, 64, 32, 16, 16)}

#: The bundled Warp model of the wide preset, float16 (``demo_model/RECIPE.md`` says how it was made).
DEMO_MODEL = Path(__file__).resolve().parent / "demo_model" / "street_warp_resnet10t.safetensors"


def small_net() -> BaselineDepthNet:
    """The reproduction's network with random weights (``module:factory`` for ``patchwrap eval``)."""
    return BaselineDepthNet(SMALL_NET["encoder"], decoder_channels=SMALL_NET["decoder_channels"])
