"""ankle-ocp: identify ankle rotation axes, plan therapy about them, run it on the rig.

Subpackages: :mod:`ankle_ocp.kinematics` (the paper's formulas, written once for numpy and CasADi),
:mod:`ankle_ocp.model` (the patient model file), :mod:`ankle_ocp.pinocchio_model` (an independent
pinocchio chain and URDF export), :mod:`ankle_ocp.app.cli` (the ``ankle-ocp`` command).
"""


__version__ = "0.1.0"
