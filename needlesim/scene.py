"""The MuJoCo scene of the insertion testbed: ``sim/testbed.xml`` specialised to one scenario.

:func:`build_scene` reads the bundled MJCF, regenerates the needle's ``<flexcomp>`` (a flexcomp is
expanded when the XML is parsed, so it is rewritten in the XML text before
:meth:`mujoco.MjSpec.from_string`), then edits the spec: body positions, tissue layer geoms, the
servo joints' damping, the ultrasound probe's start. The Python side
of the physics (springs updated each step, tip force, controllers) is :mod:`needlesim.testbed`.

World frame (axes and signs of :mod:`needlesim.conventions`):

* ``setup.kind = "template"`` (Section 2.2): ``z = 0`` is the tissue-side face of the fixed template
  (20 mm thick, ``-20 mm <= z <= 0``), the guide sits at ``z = c2``, the tissue surface at ``z = c``.
  The 200 mm needle starts straight with its tip at ``z = c + pre_insertion``.
* ``setup.kind = "base_clamped"`` (Section 2.1): ``z = 0`` is the initial position of the base
  clamp's tip; the tissue surface is fixed at ``z = L - pre_insertion`` (``L``: free length) and
  the clamp moves with the insertion stage. There is no template and no guide.

Obstacles (``[[obstacles]]``, template bench): one geom each, ``obstacle_<name>``, a cylinder or a
box at its template coordinates (conventions: world ``z = c + depth``). They collide with nothing
(``contype = conaffinity = 0``, as every geom here): they are measurement objects, and a needle
passing through one is a collision that the run's ``min_obstacle_clearance_mm`` reports
(:mod:`needlesim.obstacles`).

Ultrasound probe (Section 2.3.2): a mocap body on the tissue's ``-x`` face, on a linear stage along
``z`` (:mod:`needlesim.testbed` moves it to the imaging plane), with a camera ``"probe"`` looking along
the beam (``+x``); the camera ``"side"`` views the whole bench.

Needle model: a 1-D flexcomp, i.e. a discrete elastic rod (DER) of bending and torsion, with the
18G section: the rod's solid circular section of radius ``r = D/2`` gets
``young = EI / (pi r^4 / 4)`` so that its bending stiffness is the hollow needle's ``EI``
(:attr:`needlesim.scenario.Needle.EI_Nm2`); ``poisson = 0.3`` then gives the torsion stiffness of the
hollow steel tube to within 1 % (``G J = E I / (1 + nu)`` for both). The edges are inextensible
(flex edge equality, regularised as :data:`EDGE_REGULARISATION_SCALE` says). No vertex is pinned: every vertex is a body with three slide joints along the
world axes, so that the implicit joint springs of :mod:`needlesim.testbed` can hold it, and the
first edge's twist joint is the rotation input.

Discretisation of the clamp (the one subtle point): the DER stores the bending of the interior
vertex ``i`` over its Voronoi length ``(l_{i-1} + l_i) / 2``. When vertices ``0..j`` are held on the
axis, the rod behaves like a continuous beam clamped at ``z_j - l_{j-1} / 2``: checked to four digits
against the discrete sum ``sum phi_i (L - z_i)`` with ``phi_i = M_i h / EI``. The base-clamped rod
therefore starts half a segment behind the clamp tip with its second vertex half a segment in front
of it (``h = L / (N - 1/2)``), so that the held first edge is centred on the clamp tip and the free
length is exactly ``L``. In the template setup the material slides through the template and the
effective clamp moves within half a segment of the face (see :mod:`needlesim.testbed`).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass

import mujoco
import numpy as np

from needlesim import validation
from needlesim.bundled import bundled_folder
from needlesim.conventions import KPA, MM
from needlesim.obstacles import Cylinder, solid
from needlesim.scenario import Scenario, Simulation

TEMPLATE_THICKNESS_MM = 20.0
"""Thickness of the fixed grid template along the needle (thesis Section 2.2)."""

STEEL_DENSITY_KG_M3 = 7850.0
"""Density of the needle's stainless steel, for its mass (the hollow section's area)."""

DEFAULT_SEGMENTS = Simulation().n_segments
"""Default number of needle segments (rod edges): the scenario key ``sim.n_segments``."""

DEFAULT_TIMESTEP_S = Simulation().timestep_s
"""Default physics time step (``sim.timestep_s``); the convergence tests in tests/test_testbed.py
bound its effect."""

CARRIAGE_MASS_KG = 0.2
"""Mass of the insertion stage's carriage (the first needle vertex's body carries it)."""

GUIDE_MAX_DISPLACEMENT_MM = 10.0
"""Travel of the actuated guide stage on each lateral axis (its maximum displacement)."""

GUIDE_MAX_FORCE_N = 10.0
"""Force limit of the guide on each axis: force set-points are clipped to it and the stage stops
rather than push harder."""

GUIDE_CONTACT_N_M = 2e4
"""Lateral stiffness of the guide's contact with the needle [N/m] (its bushing): the needle point at
the guide lags the guide by ``F / 2e4`` m (0.125 mm at 2.5 N)."""

GUIDE_MAX_SPEED_MM_S = 20.0
"""Speed limit of the guide stage on each axis."""

INSERTION_SERVO_KP_N_M = 1e6
"""Stiffness of the carriage's position servo on the insertion axis.

The servos (insertion, rotation) are joint springs whose set-point
``qpos_spring`` :mod:`needlesim.testbed` moves each step, plus joint damping: an ideal PD servo that
the ``discrete`` integrator treats implicitly on the joint diagonal (MuJoCo actuators and tendons
add matrix-free coupling terms to every Newton iteration: twice the step time here)."""

ROTATION_SERVO_KP_NM_RAD = 10.0
"""Stiffness of the rotation servo on the first edge's twist angle (the rod's torsion is
``G J / l`` of about 0.06 N m/rad, so the needle base follows the command closely)."""

ROTATION_SERVO_DAMPING_NMS = 0.01
"""Damping of the rotation servo [N m s/rad]."""

EDGE_REGULARISATION_SCALE = 1e-4
"""Factor on MuJoCo's regularisation of the rod's edge-length equality rows (``flexedge_invweight0``).

MuJoCo softens every constraint row by ``R = (1 - d) / d`` times the row's diagonal estimate; under
the ``discrete`` integrator a short ``solref`` drives the impedance ``d`` to its cap ``mjMAXIMP =
0.9999`` whatever ``solimp`` says, and for flex edges the diagonal estimate is ``flexedge_invweight0``,
the inverse of the (tiny) vertex masses. The edges then yield statically, about ``1e-4 F h^2 / m``:
the 200 mm rod measured 0.15 % short at 40 segments and 2.4 % at 160 under the bevel force's axial
component of a few hundredths of a newton (independent of ``solref``, ``solimp``, solver tolerance and
``refsafe``; proportional to ``1 / m`` and to the load). Scaling the estimate by 1e-4 keeps the rows
regularised (``R > 0``) and makes the rod inextensible: 0.0002 % at 160 segments, no MuJoCo warning,
no change in speed (tests/test_testbed.py measures the length in every bundled scenario)."""

NEEDLE_MASS_SCALE = 10.0
"""Factor on the needle's mass on the template bench by default (mass scaling of a quasi-static
problem; the base-clamped bench keeps the real mass, see below).

On the template bench the insertion is quasi-static: the template and the tissue hold the needle
along its length, and its inertial forces are negligible, so its mass only conditions MuJoCo's
step. Under the ``discrete`` integrator the smooth part of the step is an iterative solve in the
metric ``M + h^2 K`` preconditioned by the vertices' 3x3 mass-and-stiffness blocks; the rod's
bending ``K`` couples the vertices far more strongly than their mass (``h^2 EI / l^3`` is about
1e5 times a vertex's mass at 40 segments), and heavier vertices cut the iterations: ``mj_step``
costs about 15 % less at 10 times the mass (the speed-up flattens beyond). Against the real mass,
scaling by 10 moved the tips of the gated template benches by at most 1.4e-4 mm (3e-3 mm with the
sensor-fed guide); tests/test_testbed_physics.py bounds it on every template bench kind. The scaled
needle (7.6 g) is still 4 % of the insertion carriage.

The base-clamped bench is not quasi-static at entry: the long free needle's tip jumps as the bevel
force builds up in the first millimetres (the entry excursion, docs/testbed.md), a transient whose size
depends on the needle's inertia (3.6 mm apart at 1 mm depth at 60 mm/s between the scaled and the
real mass, 0.12 mm at 20 mm/s; within 0.02 mm beyond 10 mm). It therefore keeps the real mass."""


def default_mass_scale(scenario: Scenario) -> float:
    """:data:`NEEDLE_MASS_SCALE` on the template bench, 1 (the real needle) on the base-clamped one."""
    return NEEDLE_MASS_SCALE if scenario.setup.kind == "template" else 1.0


TISSUE_HALF_WIDTH_MM = 40.0
"""Half the lateral width of the (visual) tissue block, on x and y."""

PROBE_HALF_THICKNESS_MM = 4.0
"""Half the probe body's extent along x (the beam direction); its face touches the tissue's -x face."""

_SCENE_FILE = "testbed.xml"


def scene_path():
    """The bundled MJCF file (an importlib resource; ``str()`` of it is a path in a normal install,
    the repository's ``sim/testbed.xml`` in a source checkout: :mod:`needlesim.bundled`)."""
    return bundled_folder("sim") / _SCENE_FILE


@dataclass(frozen=True)
class SceneGeometry:
    """Where things are, in metres in the world frame (module docstring), and the tissue layers."""

    kind: str
    n_segments: int
    segment_m: float           # reference edge length h
    rod_length_m: float        # length of the simulated rod (N h)
    tip_z0_m: float            # initial tip position
    surface_z_m: float         # tissue surface (fixed in the world)
    tissue_end_z_m: float      # far end of the tissue block
    clamp_z0_m: float          # initial clamp tip (the zero of the needle-attached z of conventions)
    template_z_m: tuple[float, float] | None  # (back face, tissue-side face); None without template
    guide_z_m: float | None    # guide plane; None without guide
    layer_start_m: np.ndarray  # layer start depths below the surface
    layer_K_Pa: np.ndarray     # spring-bed stiffness of each layer (eq. 6.3)
    tip_force_N: float         # bevel force magnitude F_t
    bevel_length_m: float      # the bevel force builds up over this depth (conventions)
    EI_Nm2: float
    mass_kg: float             # simulated needle mass (after mass scaling)


@dataclass
class Scene:
    """A compiled testbed model and the indices the stepping code needs (see :func:`build_scene`)."""

    model: mujoco.MjModel
    geometry: SceneGeometry
    xml: str                    # the generated MJCF (``spec.to_xml()``)
    vertex_body: np.ndarray     # (N+1,) body of each vertex (vertex 0 is the carriage)
    vertex_jnt: np.ndarray      # (N+1, 3) x, y, z slide joints of each vertex
    vertex_qadr: np.ndarray     # (N+1, 3) their qpos addresses
    vertex_z0: np.ndarray       # (N+1,) initial z of each vertex (body position)
    twist_qadr: np.ndarray      # (N,) qpos address of each edge's twist angle
    carriage_dof: int            # dof of the carriage's (first vertex's) z slide
    rotation_jnt: int            # twist joint of the first edge (the rotation input)
    guide_mocap: int             # mocap index of the guide (-1: no guide)
    probe_mocap: int = -1        # mocap index of the ultrasound probe (its stage moves it along z)


def needle_vertices_z(scenario: Scenario, n_segments: int) -> tuple[np.ndarray, float]:
    """Initial vertex positions along z [m] and the segment length [m] (module docstring)."""
    needle, setup, insertion = scenario.needle, scenario.setup, scenario.insertion
    pre = insertion.pre_insertion_mm * MM
    if setup.kind == "template":
        h = needle.length_mm * MM / n_segments
        tip = setup.template_to_tissue_mm * MM + pre
    else:
        h = setup.free_length_mm * MM / (n_segments - 0.5)
        tip = setup.free_length_mm * MM
    return tip - h * np.arange(n_segments, -1, -1), h


def geometry(scenario: Scenario, n_segments: int = DEFAULT_SEGMENTS,
             mass_scale: float | None = None) -> SceneGeometry:
    """The :class:`SceneGeometry` of a scenario (no MuJoCo involved); ``mass_scale`` as in
    :func:`build_scene`."""
    n = _segments(n_segments)
    scale = float(validation.positive("mass_scale", default_mass_scale(scenario) if mass_scale is None
                                      else mass_scale))
    needle, setup, insertion, tissue = scenario.needle, scenario.setup, scenario.insertion, scenario.tissue
    z, h = needle_vertices_z(scenario, n)
    pre = insertion.pre_insertion_mm * MM
    if setup.kind == "template":
        surface = setup.template_to_tissue_mm * MM
        template = (-TEMPLATE_THICKNESS_MM * MM, 0.0)
        guide = setup.guide_mm * MM
    else:
        surface = setup.free_length_mm * MM - pre
        template, guide = None, None
    area = math.pi / 4 * ((needle.outer_diameter_mm * MM) ** 2 - (needle.inner_diameter_mm * MM) ** 2)
    rod_length = n * h
    return SceneGeometry(
        kind=setup.kind, n_segments=n, segment_m=h, rod_length_m=rod_length, tip_z0_m=float(z[-1]),
        surface_z_m=surface, tissue_end_z_m=surface + (insertion.depth_mm + 20.0) * MM,
        clamp_z0_m=0.0, template_z_m=template, guide_z_m=guide,
        layer_start_m=np.array([layer.start_mm * MM for layer in tissue.layers]),
        layer_K_Pa=np.array([layer.stiffness_kPa * KPA for layer in tissue.layers]),
        tip_force_N=tissue.tip_force_N, bevel_length_m=needle.bevel_length_mm * MM, EI_Nm2=needle.EI_Nm2,
        mass_kg=STEEL_DENSITY_KG_M3 * area * rod_length * scale,
    )


def _segments(n_segments) -> int:
    if isinstance(n_segments, bool) or not isinstance(n_segments, (int, np.integer)) or n_segments < 4:
        raise ValueError(f"n_segments must be an integer >= 4, got {n_segments!r}")
    return int(n_segments)


def _flexcomp_xml(root: ET.Element, scenario: Scenario, geo: SceneGeometry) -> None:
    """Rewrite the needle flexcomp in the parsed scene file for this scenario."""
    flexcomp = root.find("./worldbody/flexcomp[@name='needle']")
    if flexcomp is None:
        raise ValueError(f"{_SCENE_FILE} must hold <flexcomp name='needle'> directly in <worldbody>")
    z, _ = needle_vertices_z(scenario, geo.n_segments)
    radius = scenario.needle.outer_diameter_mm * MM / 2
    flexcomp.set("point", " ".join(f"0 0 {value:.12g}" for value in z))
    flexcomp.set("element", " ".join(f"{i} {i + 1}" for i in range(geo.n_segments)))
    flexcomp.set("radius", f"{radius:.12g}")
    flexcomp.set("mass", f"{geo.mass_kg:.12g}")
    elasticity = flexcomp.find("elasticity")
    elasticity.set("young", f"{geo.EI_Nm2 / (math.pi * radius**4 / 4):.12g}")


OBSTACLE_RGBA = (0.93, 0.89, 0.78, 0.7)
"""Colour of the obstacle geoms (bone)."""


def _add_obstacle_geom(spec: mujoco.MjSpec, obstacle, surface_z_m: float) -> None:
    """The visual geom of one obstacle in the world (module docstring)."""
    shape = solid(obstacle)
    centre = shape.center * MM + np.array([0.0, 0.0, surface_z_m])
    common = dict(name=f"obstacle_{obstacle.name}", rgba=list(OBSTACLE_RGBA), contype=0, conaffinity=0)
    if isinstance(shape, Cylinder):
        half = shape.half_length * MM * shape.axis
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, fromto=[*(centre - half), *(centre + half)],
                                size=[shape.radius * MM, 0.0, 0.0], **common)
    else:
        spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=list(centre), size=list(shape.half_size * MM),
                                **common)


def build_scene(scenario: Scenario, n_segments: int = DEFAULT_SEGMENTS, timestep_s: float = DEFAULT_TIMESTEP_S,
                mass_scale: float | None = None, elastic_damping_s: float | None = None) -> Scene:
    """Compile the testbed model of ``scenario``.

    ``n_segments``: rod edges (>= 4). ``timestep_s``: physics time step [s]. ``mass_scale``: factor
    on the needle's mass (None: :func:`default_mass_scale`; 1: the real 18G needle's mass).
    ``elastic_damping_s``: Rayleigh damping of the rod's elasticity [s] (None: the value in the MJCF
    file).
    """
    if not isinstance(scenario, Scenario):
        raise ValueError(f"scenario must be a needlesim.scenario.Scenario, got {type(scenario).__name__}")  # noqa: TRY004
    dt = float(validation.positive("timestep_s", timestep_s))
    geo = geometry(scenario, n_segments, mass_scale)
    n = geo.n_segments
    root = ET.fromstring(scene_path().read_text(encoding="utf-8"))
    _flexcomp_xml(root, scenario, geo)
    if elastic_damping_s is not None:
        damping = float(validation.nonnegative("elastic_damping_s", elastic_damping_s))
        root.find("./worldbody/flexcomp[@name='needle']/elasticity").set("damping", f"{damping:.12g}")
    spec = mujoco.MjSpec.from_string(ET.tostring(root, encoding="unicode"))
    spec.option.timestep = dt

    for i in range(n + 1):
        for axis, joint in zip("xyz", spec.body(f"needle_{i}").joints):
            joint.name = f"needle_{i}_{axis}"
    spec.joint("needle_0_z").damping = [2 * math.sqrt(INSERTION_SERVO_KP_N_M * CARRIAGE_MASS_KG), 0, 0]
    spec.joint("needle_twist_0").damping = [ROTATION_SERVO_DAMPING_NMS, 0, 0]
    carriage = spec.body("needle_0")
    carriage.mass = CARRIAGE_MASS_KG
    carriage.inertia = [1e-4, 1e-4, 1e-4]
    carriage.add_geom(name="carriage", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.02, 0.02, 0.01],
                      pos=[0, 0, -0.01], rgba=[0.3, 0.3, 0.3, 1], contype=0, conaffinity=0)
    if geo.kind == "base_clamped":
        carriage.add_geom(name="clamp", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.004, geo.segment_m / 2],
                          pos=[0, 0, geo.segment_m / 2], rgba=[0.5, 0.5, 0.5, 1], contype=0, conaffinity=0)

    tissue = spec.body("tissue")
    length = geo.tissue_end_z_m - geo.surface_z_m
    tissue.pos = [0, 0, geo.surface_z_m + length / 2]
    tissue.first_geom().size = [TISSUE_HALF_WIDTH_MM * MM, TISSUE_HALF_WIDTH_MM * MM, length / 2]
    # the probe starts imaging the entry plane, lying on the tissue's -x face
    spec.body("probe").pos = [-(TISSUE_HALF_WIDTH_MM + PROBE_HALF_THICKNESS_MM) * MM, 0, geo.surface_z_m]
    bounds = np.append(geo.layer_start_m, length)
    for k in range(geo.layer_K_Pa.size):
        lo, hi = min(bounds[k], length), min(bounds[k + 1], length)
        shade = 0.55 + 0.35 * (k % 2)
        tissue.add_geom(name=f"layer_{k}", type=mujoco.mjtGeom.mjGEOM_BOX,
                        size=[0.035, 0.035, max((hi - lo) / 2, 1e-4)], pos=[0, 0, (lo + hi) / 2 - length / 2],
                        rgba=[0.9, shade, 0.5, 0.25], contype=0, conaffinity=0)

    if geo.kind == "template":
        for obstacle in scenario.obstacles:
            _add_obstacle_geom(spec, obstacle, geo.surface_z_m)
        spec.body("template").pos = [0, 0, -TEMPLATE_THICKNESS_MM * MM / 2]
        spec.body("template").first_geom().size = [0.03, 0.03, TEMPLATE_THICKNESS_MM * MM / 2]
        spec.body("guide").pos = [0, 0, geo.guide_z_m]
    else:
        spec.delete(spec.body("guide"))
        spec.delete(spec.body("template"))

    model = spec.compile()
    model.flexedge_invweight0[:] *= EDGE_REGULARISATION_SCALE

    def name(kind, label):
        return mujoco.mj_name2id(model, kind, label)

    J, B = mujoco.mjtObj.mjOBJ_JOINT, mujoco.mjtObj.mjOBJ_BODY
    vertex_jnt = np.array([[name(J, f"needle_{i}_{a}") for a in "xyz"] for i in range(n + 1)])
    twist = [name(J, f"needle_twist_{e}") for e in range(n - 1)] + [name(J, "needle_twist")]
    vertex_body = np.array([name(B, f"needle_{i}") for i in range(n + 1)])
    guide_mocap = int(model.body_mocapid[name(B, "guide")]) if geo.kind == "template" else -1
    probe_mocap = int(model.body_mocapid[name(B, "probe")])
    return Scene(
        model=model, geometry=geo, xml=spec.to_xml(), vertex_body=vertex_body, vertex_jnt=vertex_jnt,
        vertex_qadr=model.jnt_qposadr[vertex_jnt], vertex_z0=model.body_pos[vertex_body, 2].copy(),
        twist_qadr=model.jnt_qposadr[twist], carriage_dof=int(model.jnt_dofadr[vertex_jnt[0, 2]]),
        rotation_jnt=int(twist[0]), guide_mocap=guide_mocap, probe_mocap=probe_mocap,
    )
