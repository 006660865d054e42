"""The application on top of the stages: the ``ankle-ocp`` command, the session folder, the
whole-workflow demo and the HTML report.

:func:`ankle_ocp.app.cli.main` is the command line (``ankle-ocp``, ``python -m ankle_ocp``);
:mod:`ankle_ocp.app.workflow` strings the stages together in one session folder
(:mod:`ankle_ocp.app.session_folder`), :mod:`ankle_ocp.app.report` renders it.
"""


