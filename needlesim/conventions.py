"""Conventions used everywhere in needlesim: units, axes, signs and what "depth" means.

This is the one place they are written down; every other module refers here.

Units
-----
* Inside the code every quantity is SI (m, N, N m, Pa, s, rad).
* Public functions, configs and the CLI speak the thesis's units and carry the unit in the name:
  ``depth_mm``, ``force_N``, ``moment_Nm``, ``stiffness_kPa``, ``EI_Nm2``. They convert at the
  boundary (see :data:`MM`, :data:`KPA`) and nowhere else.
* Tissue stiffness K (Chapters 6 to 8) is a force per unit needle length per unit lateral
  displacement, N/m/m = Pa; configs give it in kPa, as the thesis does.

Axes
----
* ``z``: along the unbent needle, pointing in the insertion direction (into the tissue).
  Its origin is the clamp of the beam being modelled:

  - ``setup.kind = "base_clamped"`` (thesis Section 2.1, Chapters 3 and 4): the tip of the needle
    base clamp. The free length ``L`` (190 mm for the 200 mm needle) runs from there to the tip.
  - ``setup.kind = "template"`` (thesis Section 2.2, Chapters 5 to 8): the tissue-side face of the
    fixed grid template, which holds the needle like a clamp. The modelled length from the template
    to the tip is ``l = c + d`` (``c``: template to tissue surface).
* ``y``: the lateral axis of the steering plane. Positive ``y`` is the side toward which the bevel
  pushes the tip before any rotation, so an unsteered needle deflects toward ``+y``.
* ``x``: the second lateral axis (``x, y, z`` right-handed). The planar models ignore it; the
  MuJoCo scene, the sensors and :mod:`needlesim.models.energy_3d` report both lateral axes.

Depth
-----
* Insertion depth ``d`` is the length of needle inside the tissue, measured along ``z`` from the
  tissue surface (the entry point) to the tip. It is 0 when the tip touches the surface.
* In the base-clamped setup the inserted length ``b`` equals ``d`` and the part outside tissue is
  ``a = L - b``. In the template setup the tissue surface sits at ``z = c`` and the tip at
  ``z = c + d``.
* Positions "along the needle" (``z_mm`` of a shape) are measured from the clamp (above), never
  from the tissue surface.

Signs of loads and deflections
------------------------------
* A lateral load is positive when it pushes the needle toward ``+y``; a deflection ``u(z)`` is
  positive toward ``+y``.
* The base force/torque sensor reports the resultant of the tissue loads acting on the needle,
  taken about the clamp: a lone lateral point load ``P`` (toward ``+y``) at distance ``z`` from the
  clamp gives ``F_b = P`` and ``M_b = P z``, and deflects the needle toward ``+y``. A distributed
  load ``q(z)`` gives ``F_b = integral(q)`` and ``M_b = integral(q z)``.
* A sensor whose moment reference sits a distance ``c`` behind the clamp (thesis Section 3.2.1,
  ``c = 52.75 mm``) measures ``M_R = M_b + F_b c``; the clamp moment is ``M_b = M_R - F_b c``.
* The bevel sign is +1 while the tip force pushes toward ``+y`` and -1 after an odd number of
  180-degree rotations. The tip force is ``bevel_sign * F_t`` with ``F_t >= 0``.
* Roll angle (both lateral axes): ``phi`` [deg] is the needle tip's rotation about the needle
  axis since the start, right-handed about ``+z``; the testbed turns the base
  (:meth:`~needlesim.testbed.Testbed.set_rotation_deg`) and the rod's torsion carries the angle to
  the tip. The bevel pushes the tip along :func:`bevel_direction` ``(-sin phi, cos phi)`` in
  ``(x, y)``: ``+y`` at 0, ``-x`` at 90, ``-y`` at 180 (the bevel sign -1), ``+x`` at 270; the tip
  force is ``F_t (-sin phi, cos phi)`` and the bevel sign is its ``y`` part, ``cos phi``. The
  MuJoCo testbed's bevel force follows the rod's material frame and agrees
  (tests/test_energy_3d.py): a base rotation by 90 degrees turns it to ``-x``.
* Lateral guide forces follow the load sign above: the thesis's ``F_l = -2.5 N`` pushes toward
  ``-y``, against the bevel-induced deflection.
* Direction of a lateral guide force (``steering.lateral[].direction_deg``, ``theta`` [deg]): the
  polar angle of the force in the transverse ``(x, y)`` plane, from ``+x`` toward ``+y``
  (right-handed about ``+z``, like the roll angle): the force ``force_N (cos theta, sin theta)``
  (:func:`force_direction`), so 90 (the default) is the planar ``+y`` of the sign above and a
  negative ``force_N`` pushes the opposite way. The bevel at the roll ``phi`` pushes along the
  direction ``phi + 90``: a guide force at ``direction_deg = phi + 90`` pushes where that bevel does.

Template coordinates (scenario ``[target]`` and ``[[obstacles]]``)
------------------------------------------------------------------
Points are given in mm as ``(x, y, depth)`` in the template setup: ``x`` and ``y`` the lateral
axes above, from the needle's unbent axis (the template hole it goes through), and ``depth``
below the tissue surface along ``z`` (the world ``z = c + depth`` of :mod:`needlesim.scene`).
Directions (a cylinder's axis) are ``(x, y, z)`` vectors in the same axes.

Tissue physics (both engines)
-----------------------------
The rule the spring-bed tissue follows is written here once; the MuJoCo testbed
(:mod:`needlesim.testbed`) and the energy model (:mod:`needlesim.models.energy`) each implement
it, in code that shares nothing (the same rule on purpose, so the energy model is a fast solver of
the testbed's physics and the finite-element beams of the tests are a third implementation).

* Tissue coordinates are fixed in space: depth ``s >= 0`` below the surface, lateral ``u`` (per
  axis). The tissue acts on the inserted needle (``0 <= s <= d``) as a bed of springs, a force per
  unit length ``q(s) = -K(s) (u(s) - u_t(s))`` (eq. 6.3; ``K`` per layer), distributed along the
  needle, where ``u_t`` is the *cut path*: where the needle cut the tissue, at rest.
* The cut path starts at the entry point on the axis, ``u_t(0) = 0``; a pre-insertion is cut
  straight (``u_t = 0``). It grows only while the tip advances into uncut tissue (``d > s_max``,
  the deepest depth reached); a retracting needle leaves it as it is.
* ``tissue.path_rule = "tip_relaxation"`` (default): the newest cut starts along the tip's heading
  and relaxes toward the *cutting point* ``c`` over the insertion length ``l``
  (``tissue.path_relaxation_mm``, default 3.5 mm, the bevel's axial length), first order in the
  depth at the tip::

      dp/ds = theta + (c - p) / l,     c = u_tip + delta n,

  where ``p`` is the path at the tip's depth, ``theta`` the tip's lateral slope, ``u_tip`` the
  tip's lateral position, and ``delta n`` the cutting offset: ``delta`` (``tissue.cutting_offset_mm``,
  default 0) along the bevel's lateral direction ``n`` (:func:`bevel_direction`; the planar models'
  bevel sign), built up with the bevel force's ramp below. ``l -> 0`` is the thesis's
  ``tip_position``; ``l -> infinity`` (and ``delta = 0``) is ``tip_heading``. Mechanics: the bevel
  cuts where its edge is, so a lateral move of the tip is carried into the new cut, but the
  tissue's cutting zone at the tip is compliant over about a bevel length, so the cut follows the
  tip with a lag, not at once: the tip-position/heading mix of the needle models of lagadic/ustk
  (its path update "WithTipMix") and of the lateral tip compliance of cutting models of bevel tips
  (Misra et al., IJRR 29(13), 2010; Khadem, Rossa et al., RA-L 2016), the way p-y curves give a
  laterally loaded pile a soil reaction that builds up over a length (Matlock 1970). The cutting
  offset makes the bevel's lateral effect a displacement the tissue imposes instead of a dead
  load, so it cannot throw a long compliant needle off the axis; the base-clamped benches use it
  (their 190 mm free needle), the template benches the tip force. The springs between the deepest
  cut point and the tip are anchored on the chord to the newest path point. Each implementation
  takes ``f = theta + c / l`` linear over an advance ``a`` and integrates the linear equation
  exactly, ``p_new = e^{-a/l} p_last + w_last f_last + w_new f_new``
  (:func:`needlesim.models.energy.relaxation_weights`; the testbed and the finite-element beam of
  the tests have their own code for it, a discretisation shared on purpose so that they converge
  alike). The rule converges in step and discretisation on every bench (tests/test_energy.py,
  tests/test_testbed_physics.py).
* ``tissue.path_rule = "tip_heading"``: the tissue is cut along the tip's heading,
  ``du_t/ds (s) = theta(s)``, the tip's lateral slope ``du/dz`` when it reached ``s``; the newest
  springs, between the deepest cut point and the tip, are anchored on that extension,
  ``u_t(s) = u_t(s_max) + (s - s_max) theta``. The tip may therefore sit off the cut path, held by
  the springs, and the bevel force steers the needle by turning its heading: the tip moves along
  its direction, as in the nonholonomic model of Webster et al. (IJRR 25(5), 2006), while the
  tissue resists any lateral motion of the tip, as in the spring-based needle-tissue models of
  Roesthuis et al. (IEEE BioRob 2012) and Chevrie, Krupa and Babel (IEEE IROS 2016). Well-posed,
  but the path has no memory of a lateral tip displacement, so a guide's push springs back when
  it releases: on the template bench the guide moves the tip several times less than on the
  thesis's phantoms (Section 6.5: -3.5 N from 10 mm removes 26 % of the tip, not 90 %).
* ``tissue.path_rule = "tip_position"``: the thesis's Chapter 6 rule (eq. 6.3 with the tip path):
  ``u_t(s)`` is the tip's lateral position when it reached ``s``, and the newest springs are tied
  to the straight line from the deepest cut point to the current tip, so they are unstretched
  wherever the tip goes. Nothing but the springs behind the tip restrains it; on the base-clamped
  bench this is ill-posed (the result depends on the insertion step and does not converge); on
  the template bench it converges.
* Bevel force: magnitude ``F_t(d) = F_t min(1, max(0, d - d_pre) / b)`` (``b =
  needle.bevel_length_mm``; 0 gives the full force from entry, the thesis's assumption; ``d_pre =
  insertion.pre_insertion_mm``), zero for ``d <= 0``; it acts at the tip, normal to the needle,
  along the bevel direction (``+y`` before any rotation). The force builds up while the bevel face
  embeds in the tissue (the tissue's reaction on the bevel face, Misra et al., IJRR 29(13), 2010);
  ``b`` is the bevel's axial length, ``D / tan(bevel angle)``. The pre-insertion is cut straight
  without load (above), so at the start of the run the bevel face has not yet loaded the tissue:
  its force builds up as it cuts the first bevel length of new tissue, from ``d_pre`` to
  ``d_pre + b`` (previously a pre-inserted needle got the full force as a step at the start of
  the run, which on the long base-clamped needle produced a dynamic swing). With ``d_pre = 0``
  this is ``F_t min(1, d / b)``.
* The thesis's analytic models running in lockstep with the testbed keep the thesis's own
  assumptions (``tip_position``, full bevel force from entry): with the default physics their
  errors against the testbed are model errors, as Table 6.2's are against the experiment.
"""

import math

MM = 1e-3
"""Metres per millimetre: ``length_m = length_mm * MM``."""

KPA = 1e3
"""Pascal per kilopascal: ``stiffness_Pa = stiffness_kPa * KPA``."""

EI_18G_NM2 = 0.01572
"""Flexural rigidity of the 18G brachytherapy needle, E I = 200 GPa x 7.86e-14 m^4 (thesis 3.2.2)."""


def bevel_direction(roll_deg: float) -> tuple[float, float]:
    """The lateral unit vector ``(x, y)`` toward which the bevel pushes the tip at the roll angle
    ``roll_deg`` (``phi``, right-handed about ``+z``; see "Signs" above): ``(-sin phi, cos phi)``.

    Exact at multiples of 90 degrees, so that 0 and 180 give the planar bevel signs +1 and -1 with
    ``x`` exactly 0.
    """
    quarter, rest = divmod(float(roll_deg), 90.0)
    if rest == 0.0:
        return ((0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 0.0))[int(quarter) % 4]
    phi = math.radians(roll_deg)
    return -math.sin(phi), math.cos(phi)


def force_direction(direction_deg: float) -> tuple[float, float]:
    """The lateral unit vector ``(cos theta, sin theta)`` of a guide force at the direction
    ``direction_deg`` (``theta``, from ``+x`` toward ``+y``; see "Signs" above), exact at multiples
    of 90 degrees (90 gives ``(0, 1)``, the planar ``+y``): the bevel direction of the roll
    ``theta - 90``."""
    return bevel_direction(float(direction_deg) - 90.0)
