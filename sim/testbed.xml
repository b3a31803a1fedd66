<!--
  Needle insertion testbed (thesis Section 2.2, template setup), world frame of
  needlesim.conventions: z along the needle into the tissue, origin at the tissue-side face of the
  fixed template, y the steering plane. Units: m, kg, s.

  This file is a complete scene on its own (default geometry: c = 36 mm, c1 = 9 mm, 5 mm
  pre-insertion, 40 needle segments). needlesim.scene regenerates the needle's flexcomp for each
  scenario (segment count, length, section, mass), moves the bodies, adds the tissue layers and
  the carriage, and removes the template and guide for the base-clamped setup. The spring-bed
  tissue, template, guide contact, clamp and servo forces are joint springs on the needle's
  vertices that needlesim.testbed updates every step; every geom here is visual only.

  Needle: 18G (EI = 0.01572 N m^2; the real mass here, scaled by needlesim.scene.NEEDLE_MASS_SCALE
  in the generated scenes) as a discrete elastic rod of solid radius 0.635 mm, so
  young = EI / (pi r^4 / 4) = 1.2308e11 Pa; inextensible through the edge equality.

  Solver tolerance 1e-2: on every gated bench kind (Table 6.1 scenarios 1, 2, 3, 5 and the Chapter 3
  base-clamped bench) the tip is the same to 3e-5 mm as with 1e-6, and a step costs about 25 % less
  (it bounds both the Newton solve and MuJoCo's iterative solve of the rod's stiffness).
-->
<mujoco model="needle_testbed">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.01" integrator="discrete" solver="Newton" tolerance="1e-2" iterations="400"
          gravity="0 0 0"/>
  <visual>
    <global offwidth="1280" offheight="960"/>
  </visual>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light name="top" pos="0 0.3 0.1" dir="0 -1 0"/>
    <camera name="side" pos="0.4 0 0.08" xyaxes="0 1 0 0 0 1"/>
    <!-- Fixed grid template, 20 mm thick (Section 2.2); its tissue-side face is z = 0. -->
    <body name="template" pos="0 0 -0.01">
      <geom name="template" type="box" size="0.03 0.03 0.01" rgba="0.6 0.6 0.65 0.5"/>
    </body>
    <!-- Actuated guide at z = c2 = c - c1: a position-controlled two-axis lateral stage, moved by
         needlesim.testbed (mocap); its contact with the needle is a spring set there. -->
    <body name="guide" pos="0 0 0.027" mocap="true">
      <geom name="guide" type="box" size="0.015 0.015 0.0015" rgba="0.2 0.4 0.8 0.6"/>
    </body>
    <!-- Spring-bed tissue block; its surface is z = c. Layers are added per scenario. -->
    <body name="tissue" pos="0 0 0.116">
      <geom name="tissue_block" type="box" size="0.04 0.04 0.08" rgba="0.9 0.7 0.6 0.15"/>
    </body>
    <!-- Virtual transverse ultrasound probe (Section 2.3.2) on a linear stage along the insertion
         axis: a mocap body that needlesim.testbed moves to the imaging plane z = z_probe. It lies on
         the tissue's -x face (the beam runs along +x); its camera looks along the beam. -->
    <body name="probe" pos="-0.0445 0 0.036" mocap="true">
      <geom name="probe" type="box" size="0.004 0.019 0.003" rgba="0.15 0.15 0.2 1"/>
      <camera name="probe" pos="0.0045 0 0" xyaxes="0 1 0 0 0 -1" fovy="45"/>
    </body>
    <!-- Needle: 200 mm, tip at z = c + 5 mm, 40 segments (regenerated per scenario). -->
    <flexcomp name="needle" type="direct" dim="1" radius="0.000635" mass="0.000756" rgba="0.8 0.8 0.85 1"
              point="0 0 -0.159 0 0 -0.154 0 0 -0.149 0 0 -0.144 0 0 -0.139 0 0 -0.134 0 0 -0.129 0 0 -0.124 0 0 -0.119 0 0 -0.114 0 0 -0.109 0 0 -0.104 0 0 -0.099 0 0 -0.094 0 0 -0.089 0 0 -0.084 0 0 -0.079 0 0 -0.074 0 0 -0.069 0 0 -0.064 0 0 -0.059 0 0 -0.054 0 0 -0.049 0 0 -0.044 0 0 -0.039 0 0 -0.034 0 0 -0.029 0 0 -0.024 0 0 -0.019 0 0 -0.014 0 0 -0.009 0 0 -0.004 0 0 0.001 0 0 0.006 0 0 0.011 0 0 0.016 0 0 0.021 0 0 0.026 0 0 0.031 0 0 0.036 0 0 0.041"
              element="0 1 1 2 2 3 3 4 4 5 5 6 6 7 7 8 8 9 9 10 10 11 11 12 12 13 13 14 14 15 15 16 16 17 17 18 18 19 19 20 20 21 21 22 22 23 23 24 24 25 25 26 26 27 27 28 28 29 29 30 30 31 31 32 32 33 33 34 34 35 35 36 36 37 37 38 38 39 39 40">
      <edge equality="true" solref="0.0002 1"/>
      <elasticity young="1.2308e11" poisson="0.3" damping="0.01"/>
      <contact contype="0" conaffinity="0"/>
    </flexcomp>
  </worldbody>
</mujoco>
