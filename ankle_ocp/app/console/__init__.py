"""The clinic console (``ankle-ocp serve``): patients, the live foot on the rig, a stop on screen.

One more front end of the application: its motions are the pipeline's stages
(:mod:`ankle_ocp.app.pipeline`) and its patients, visits and files the patient record's
(:mod:`ankle_ocp.app.record`), never an implementation of their own (docs/console.md).
"""
