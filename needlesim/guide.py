"""The actuated needle guide's stage and its force controller (thesis Section 2.2), written once for
every bench engine.

The guide is a two-axis lateral stage between the template and the tissue at ``z = c2``; it touches
the needle through a contact spring (:data:`needlesim.scene.GUIDE_CONTACT_N_M`), and its force sensor
reads the contact force. :class:`GuideStage` holds the stage's state and moves it once per time step
(:meth:`GuideStage.update`); each engine computes the contact force from the stage position and its
own needle (the MuJoCo testbed through an implicit joint spring, the energy-model bench through the
model's quasi-static response at the guide). Units: positions in m inside (the public accessors of
the benches speak mm), forces in N; axes of :mod:`needlesim.conventions`.

Modes:

* ``"force"``: admittance control, a PID in velocity form on the force error moves the stage,
  ``dg = kp (e - e_1) + ki e dt + kd (e - 2 e_1 + e_2) / dt`` per axis, ``e`` the set-point minus
  the force fed back (the guide sensor's reading, or the true force);
* ``"displacement"``: the stage moves to a held displacement, and stops rather than push harder
  than the guide's force limit :data:`~needlesim.scene.GUIDE_MAX_FORCE_N`;
* ``"off"``: retracted, no contact.

In every mode the stage moves at most :data:`~needlesim.scene.GUIDE_MAX_SPEED_MM_S` and stays within
its travel :data:`~needlesim.scene.GUIDE_MAX_DISPLACEMENT_MM`.
"""

from __future__ import annotations

from needlesim import validation
from needlesim.conventions import MM
from needlesim.scene import GUIDE_MAX_DISPLACEMENT_MM, GUIDE_MAX_FORCE_N, GUIDE_MAX_SPEED_MM_S

DEFAULT_GUIDE_GAINS = (2e-5, 3e-3, 0.0)
"""Default guide force PID gains (kp [m/N], ki [m/(N s)], kd [m s/N]) acting on the stage position.
The loop sees the needle's lateral stiffness at the guide in series with the contact spring, at most
:data:`~needlesim.scene.GUIDE_CONTACT_N_M`, so these gains are stable for time steps up to about
15 ms; the force settles within about 0.2 s."""

GUIDE_MODES = ("force", "displacement", "off")


class GuideStage:
    """State and controller of the guide stage (module docstring). ``gains``: (kp, ki, kd), see
    :data:`DEFAULT_GUIDE_GAINS`."""

    def __init__(self, gains: tuple[float, float, float] = DEFAULT_GUIDE_GAINS):
        values = validation.nonnegative("guide_gains", gains)
        if values.shape != (3,):
            raise ValueError(f"guide_gains must be (kp, ki, kd), got {gains!r}")
        self.gains = tuple(float(g) for g in values)
        self.reset()

    def reset(self) -> None:
        """Centred, in force mode at 0 N, the controller at rest."""
        self.mode = "force"
        self.setpoint_N = (0.0, 0.0)
        self.displacement_m = (0.0, 0.0)
        self.x_m = self.y_m = 0.0
        self._e1 = self._e2 = (0.0, 0.0)

    @property
    def active(self) -> bool:
        """The guide touches the needle (not ``"off"``)."""
        return self.mode != "off"

    def set_force(self, setpoint_N: tuple[float, float], force_N: tuple[float, float]) -> None:
        """Force mode toward ``setpoint_N`` (x, y), clipped to the guide's force limit; ``force_N``:
        the contact force now (a switch from another mode starts the PID from its error)."""
        self.setpoint_N = tuple(min(max(float(v), -GUIDE_MAX_FORCE_N), GUIDE_MAX_FORCE_N) for v in setpoint_N)
        if self.mode != "force":
            self._e1 = self._e2 = (self.setpoint_N[0] - force_N[0], self.setpoint_N[1] - force_N[1])
        self.mode = "force"

    def set_displacement(self, displacement_mm: tuple[float, float]) -> None:
        """Displacement mode: hold the stage at ``displacement_mm`` (x, y) from the axis."""
        validation.at_most("displacement_mm", abs(float(displacement_mm[0])), GUIDE_MAX_DISPLACEMENT_MM,
                           f"the guide travel {GUIDE_MAX_DISPLACEMENT_MM} mm in magnitude")
        validation.at_most("displacement_mm", abs(float(displacement_mm[1])), GUIDE_MAX_DISPLACEMENT_MM,
                           f"the guide travel {GUIDE_MAX_DISPLACEMENT_MM} mm in magnitude")
        self.displacement_m = (float(displacement_mm[0]) * MM, float(displacement_mm[1]) * MM)
        self.mode = "displacement"

    def release(self) -> None:
        """Retract the guide (no contact)."""
        self.mode = "off"

    def update(self, force_N: tuple[float, float], dt_s: float) -> None:
        """Move the stage over one time step ``dt_s`` [s], given the force fed back ``force_N``
        (x, y) [N]: the PID in force mode, the held displacement otherwise (module docstring)."""
        if self.mode == "off":
            return
        mx, my = force_N
        if self.mode == "force":
            kp, ki, kd = self.gains
            (e1x, e1y), (e2x, e2y) = self._e1, self._e2
            ex, ey = self.setpoint_N[0] - mx, self.setpoint_N[1] - my
            dx = kp * (ex - e1x) + ki * ex * dt_s + kd * (ex - 2 * e1x + e2x) / dt_s
            dy = kp * (ey - e1y) + ki * ey * dt_s + kd * (ey - 2 * e1y + e2y) / dt_s
            self._e2, self._e1 = self._e1, (ex, ey)
        else:
            dx, dy = self.displacement_m[0] - self.x_m, self.displacement_m[1] - self.y_m
            # the force limit: the stage stops rather than push harder
            if abs(mx) >= GUIDE_MAX_FORCE_N and dx * mx > 0:
                dx = 0.0
            if abs(my) >= GUIDE_MAX_FORCE_N and dy * my > 0:
                dy = 0.0
        step = GUIDE_MAX_SPEED_MM_S * MM * dt_s
        travel = GUIDE_MAX_DISPLACEMENT_MM * MM
        self.x_m = min(max(self.x_m + min(max(dx, -step), step), -travel), travel)
        self.y_m = min(max(self.y_m + min(max(dy, -step), step), -travel), travel)
