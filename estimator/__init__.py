"""TagNav estimator: pure computation (Lie groups, camera, tag map, filters, detection, and the
per-vehicle estimation core that runs them on twists and frames: core.py).

No sockets, files or threads here; I/O lives in ``link`` and ``gcs``.
"""
