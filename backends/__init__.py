"""Estimators and their models: motion and measurement models, EKF localization, EKF-SLAM, graph SLAM.

Each backend consumes controls ``u_t`` and observations ``z_t`` and imports only the vocabulary in
``pipeline.types`` and the pose helpers of ``pipeline.geometry``.
"""
