"""The offline studies behind ``tagnav montecarlo``, ``tagnav tags`` and ``tagnav audit``.

The Monte Carlo study of the paper (:mod:`gcs.study.montecarlo`, figures in
:mod:`gcs.study.figures`), printable tag sheets (:mod:`gcs.study.tag_sheets`) and the
installation audit of a recorded flight (:mod:`gcs.study.audit`). They run the estimator the
service runs; the scripts in ``tools/`` call them.
"""
