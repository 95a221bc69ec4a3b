"""The closed set of appearance regimes and where each one's image stream lives in a trajectory.

Three frame-aligned grayscale streams (seed paper, "Appearance-Regime Switching"): nominal images,
images with motion blur, and images with motion blur plus gamma-domain sensor noise. A regime
switch changes only the observed image; geometry, flow and frame index stay the same.
"""

from __future__ import annotations

import enum

#: Group inside a trajectory that holds the regime streams.
IMAGES_GROUP = "images"


class Regime(str, enum.Enum):
    """An appearance regime; its value names the stream ``images/<value>`` (T,H,W) uint8."""

    NOMINAL = "nominal"
    BLUR = "blur"
    BLUR_NOISE = "blur_noise"

    @property
    def array_path(self) -> str:
        """Path of this regime's stream inside a trajectory group, e.g. ``images/blur``."""
        return f"{IMAGES_GROUP}/{self.value}"

    @property
    def needs_blur(self) -> bool:
        """Whether the stream is made from the motion-blurred frame."""
        return self is not Regime.NOMINAL

    @property
    def needs_noise(self) -> bool:
        """Whether the stream carries gamma-domain sensor noise."""
        return self is Regime.BLUR_NOISE
