"""Monte-Carlo studies over a population of patients on the digital twin, run on Dask.

``spec`` reads STUDY.toml, ``tasks`` holds the pure per-task functions (one patient × arm, or one
session of a cohort), ``engine`` runs tasks on a ``dask.distributed`` cluster and keeps every
finished row on disk (resume), ``summary`` writes the tidy table and the HTML summary.
"""
