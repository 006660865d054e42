"""The clinic console (``ankle-ocp serve``): patients, the live foot on the rig, a stop on screen.

One more front end of the application: its actions call the stages through ``adapter`` (the
typed pipeline once it is merged), never an implementation of their own.
"""
