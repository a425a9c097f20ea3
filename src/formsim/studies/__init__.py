"""Studies: many runs of one scenario, measured the same way.

:mod:`.compare` runs several protocols; :mod:`.sweep` runs a grid of scenario values
times seeded initial states (Dask); :mod:`.tune` searches gains with Optuna. What they
share: :mod:`.scenarios` (scenario data with overrides, and its fingerprint),
:mod:`.initial_states` (the seeded ``--init`` distributions) and :mod:`.specs` (numbers
in option specs). Studies may import the core and :mod:`formsim.outputs`; neither
imports studies.
"""
