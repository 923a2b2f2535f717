"""TagNav estimator: pure computation (Lie groups, camera, tag map, filters, detection).

No sockets, files or threads here; I/O lives in ``link`` and ``gcs``.
"""
