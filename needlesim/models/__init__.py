"""The analytic models of the thesis, one module per model family.

* :mod:`needlesim.models.quasistatic`: Chapter 3, force/torque-based deflection estimation.
* :mod:`needlesim.models.bicycle`: Chapter 4, kinematic bicycle model and rotation-depth search.
* :mod:`needlesim.models.lateral`: Chapter 5, clamped needle with a lateral point load.
* :mod:`needlesim.models.energy`: Chapter 6 energy model, tip-force identification, Chapter 7 inverse model.
* :mod:`needlesim.models.energy_3d`: the Chapter 6 energy model in both lateral axes (guide force as
  a 2-vector, the bevel at any roll angle).
* :mod:`needlesim.models.profiles`: lateral-force segments and bevel sign along an insertion.
* :mod:`needlesim.models.control`: Section 6.4 bang-bang rotation and PI lateral force.
* :mod:`needlesim.models.planning`: Chapter 7 trajectory planner, pattern search, on-line tracking.
* :mod:`needlesim.models.identification`: Chapter 8 tissue stiffness identification, indentation.
"""
