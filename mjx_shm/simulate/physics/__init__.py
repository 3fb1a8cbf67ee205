"""The model's physics, written once for every engine (`mjx_shm.simulate`, first layer).

tree.py (rigid-body tree as scalar arithmetic), contact.py (penalty contact with a static
friction regime), signal.py (platform motion), divergence.py (when a run is not a seated
body), codegen.py (the scalar programs as C source). These modules import `mjx_shm.model` and
each other only: never an engine, the backend choice or the settings above them.
"""
