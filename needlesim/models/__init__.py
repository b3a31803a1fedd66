"""The analytic models of the thesis, one module per model family.

* :mod:`needlesim.models.quasistatic`: Chapter 3, force/torque-based deflection estimation.
* :mod:`needlesim.models.bicycle`: Chapter 4, kinematic bicycle model and rotation-depth search.
* :mod:`needlesim.models.lateral`: Chapter 5, clamped needle with a lateral point load.
"""
