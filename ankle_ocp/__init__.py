"""ankle-ocp: identify ankle rotation axes, plan therapy about them, run it on the rig.

This package is two floors of three (docs/architecture.md). Everything but :mod:`ankle_ocp.app`
is the shared domain every stage imports: :mod:`~ankle_ocp.kinematics` (the paper's formulas,
written once for numpy and CasADi), :mod:`~ankle_ocp.model` (the patient model and its JSON),
:mod:`~ankle_ocp.chain` (the closed chain), :mod:`~ankle_ocp.encoders`, :mod:`~ankle_ocp.limits`,
:mod:`~ankle_ocp.moves`, :mod:`~ankle_ocp.rom`, :mod:`~ankle_ocp.envelope` (the joint-space ROM
envelope checked at run time), :mod:`~ankle_ocp.faults` and the file formats in
:mod:`ankle_ocp.formats`. :mod:`ankle_ocp.app` is the application on top of the stages
(``identification``, ``trajectories``, ``hil``): the ``ankle-ocp`` command, the workflow, the report.
"""
__version__ = "0.1.0"
