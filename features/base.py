"""What every extractor shares: the defaults of the ``FeatureExtractor`` interface (``pipeline.stages``).

An extractor turns a SensorFrame into landmark observations in the base frame (z, R, signature).
By default it reads the odometry's deskewed points, and cannot say which true landmarks it could
have seen (so ``slamkit features --score`` scores only its precision).
"""

from __future__ import annotations

import numpy as np

from pipeline.types import SensorFrame


class ExtractorDefaults:
    """Mixed into each extractor: the interface's members most extractors leave as they are."""

    reads_deskewed = True

    def visible(self, frame: SensorFrame, centres: np.ndarray, radii: np.ndarray, kinds: np.ndarray) -> np.ndarray | None:
        """Which true landmarks it could have found in the frame: not known for this extractor."""
        return None
