"""Log sources: read a recording and yield frames in time order.

``open_source`` picks the reader by the file: CARMEN text logs by their suffix, GTSAM ``load2D``
landmark logs (Victoria Park) by their first record, folders of LiDAR scans or of camera images
(TUM RGB-D, KITTI stereo) by what they hold, MCAP and ROS 1 / ROS 2 bags otherwise (by their
first bytes). Every source has
``primary_topic``, ``kind``, ``frame_count`` (None when unknown) and iterates SensorFrames, or
LandmarkFrames for a landmark log.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from pipeline.sources.config import SourceConfig

if TYPE_CHECKING:
    from pipeline.sources.carmen import CarmenSource
    from pipeline.sources.image_folders import KittiStereoSource, TumRgbdSource
    from pipeline.sources.landmark_log import LandmarkLogSource
    from pipeline.sources.mcap_source import McapSource
    from pipeline.sources.scan_folder import ScanFolderSource


def open_source(path: str | Path, config: SourceConfig) -> (McapSource | CarmenSource | LandmarkLogSource | ScanFolderSource
                                                             | TumRgbdSource | KittiStereoSource):
    """The source for a log: CARMEN (``.clf``, ``.log``, optionally compressed), a landmark log, a
    folder of scans (KITTI's velodyne/, .pcd/.ply) or of images (a TUM RGB-D sequence, a KITTI
    sequence's image_0/image_1: its LiDAR is read unless ``--topic image_0``), or MCAP and ROS bags.
    The readers are imported here, not with the package: ``pipeline.sources.config`` is read by
    every command's start-up."""
    from pipeline.sources.carmen import CarmenSource, is_carmen
    from pipeline.sources.image_folders import KittiStereoSource, TumRgbdSource
    from pipeline.sources.landmark_log import LandmarkLogSource, is_landmark_log
    from pipeline.sources.mcap_source import McapSource
    from pipeline.sources.scan_folder import ScanFolderSource

    path = Path(path)
    if is_carmen(path):
        return CarmenSource(path, config.carmen_stamp)
    if is_landmark_log(path):
        return LandmarkLogSource(path, config.landmark_noise)
    folder = folder_layout(path, config)
    if folder in ("tum", "kitti_stereo"):
        return TumRgbdSource(path, config) if folder == "tum" else KittiStereoSource(path, config)
    if folder is not None:
        return ScanFolderSource(path, folder)
    return McapSource(path, config)


def folder_layout(path: Path, config: SourceConfig) -> str | None:
    """What a folder log holds: "kitti" or "scans" (LiDAR), "tum" or "kitti_stereo" (images), else None.
    A KITTI sequence with both is read as LiDAR unless its left camera is asked for (``--topic image_0``)."""
    from pipeline.sources.image_folders import image_folder_kind
    from pipeline.sources.scan_folder import folder_kind

    scans, images = folder_kind(path), image_folder_kind(path)
    if images is not None and (scans is None or config.primary_topic == "image_0"):
        return images
    return scans
