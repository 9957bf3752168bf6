"""Feature extractors: a SensorFrame in, landmark observations in the robot frame out.

One module per family (range-scan lines/corners/minima, 3D poles and planes, image keypoints),
each behind one interface and a registry; they import only the vocabulary in ``pipeline.types``.
"""
