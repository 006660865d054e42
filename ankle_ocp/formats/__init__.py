"""The project's files, each with its one reader and one writer side by side (docs/formats.md):
:mod:`~ankle_ocp.formats.session` (session CSV and its ``#`` header), :mod:`~ankle_ocp.formats.pattern`,
:mod:`~ankle_ocp.formats.plan` (plan CSV and summary JSON), :mod:`~ankle_ocp.formats.runlog`; what
they share (rows, comments, number cells, headers) is :mod:`~ankle_ocp.formats.csvtext`; the TOML
files (rig, protocol, study) are read by :mod:`~ankle_ocp.formats.tomltext`. The model
JSON is :class:`ankle_ocp.model.PatientModel` (``load``/``save``)."""
