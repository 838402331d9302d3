<!--
  DEEP Robotics Lite3, written for this project from ../shared/lite3_spec.md (kinematic tree,
  masses, inertias, joint ranges, torque limits). Collision geometry is primitives only: MJX does
  not collide cylinders with heightfields, and its hfield cost grows with each geom's bounding
  radius (see docs/env.md), so only the feet collide with the terrain by default; the torso,
  thigh and shank primitives are class "body_col"/"shank_col" and are switched on or off by
  envs/lite3.py (EnvConfig.control.collision); each thigh has a box (mode "all") and a capsule
  reaching the knee (mode "legs"). No robot geom collides with another robot geom
  (contype 0): self-collision is off.

  The terrain heightfield below is a placeholder: envs/lite3.py sizes it and writes its heights
  from the terrain grid before compiling (one truth for physics, depth and the map).
-->
<mujoco model="lite3">
  <compiler angle="radian" autolimits="true"/>
  <!-- 5 ms physics, 4 substeps per 50 Hz control step. One solver iteration with five line-search
       steps is what MuJoCo Playground's quadrupeds use on MJX; eulerdamp off because joint
       damping is zero (the PD damping is explicit in the control law), so the implicit damping
       pass would only cost time. -->
  <option timestep="0.005" iterations="1" ls_iterations="5" cone="pyramidal" jacobian="dense">
    <flag eulerdamp="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" friction="0.05 0.005 0.0001" condim="3" rgba="0.55 0.55 0.6 1"/>
    <joint armature="0.01" damping="0.0" frictionloss="0.0"/>
    <motor ctrllimited="true"/>
    <default class="visual">
      <geom group="2" contype="0" conaffinity="0" density="0" mass="0"/>
    </default>
    <default class="foot">
      <!-- the only default terrain contact: contype 1 meets the terrain's conaffinity 1 -->
      <geom type="sphere" size="0.022" contype="1" conaffinity="0" group="3" mass="0" rgba="0.1 0.1 0.1 1"/>
    </default>
    <default class="body_col">
      <geom group="3" mass="0" density="0" contype="0" conaffinity="0" rgba="0.8 0.3 0.3 0.4"/>
    </default>
    <default class="shank_col">
      <geom type="capsule" group="3" mass="0" density="0" contype="0" conaffinity="0" rgba="0.3 0.3 0.8 0.4"/>
    </default>
    <default class="hipx">
      <joint axis="-1 0 0" range="-0.523 0.523"/>
      <motor ctrlrange="-24 24"/>
    </default>
    <default class="hipy">
      <joint axis="0 -1 0" range="-2.67 0.314"/>
      <motor ctrlrange="-24 24"/>
    </default>
    <default class="knee">
      <joint axis="0 -1 0" range="0.524 2.792"/>
      <motor ctrlrange="-36 36"/>
    </default>
  </default>

  <asset>
    <hfield name="terrain" nrow="2" ncol="2" size="1 1 1 0.1"/>
    <material name="ground" rgba="0.45 0.5 0.45 1"/>
    <material name="robot" rgba="0.55 0.55 0.6 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 5" dir="0 0 -1" directional="true"/>
    <!-- friction of the terrain is randomised per episode; robot geoms have friction 0.05, and
         MuJoCo takes the larger of the two, so the terrain's value is the contact's. -->
    <geom name="terrain" type="hfield" hfield="terrain" contype="0" conaffinity="1"
          friction="1.0 0.005 0.0001" material="ground"/>

    <body name="TORSO" pos="0 0 0.375">
      <freejoint name="floating_base"/>
      <inertial pos="0 0 0" mass="5.6056" diaginertia="0.02456 0.05518 0.07016"/>
      <geom name="torso_vis" class="visual" type="box" size="0.25 0.05 0.06" pos="0 0 0.01" material="robot"/>
      <geom name="torso_col1" class="body_col" type="box" size="0.25 0.05 0.06" pos="0 0 0.01"/>
      <geom name="torso_col2" class="body_col" type="box" size="0.125 0.1 0.06" pos="0 0 0.01"/>
      <site name="imu" pos="0 0 0"/>
      <!-- depth camera: 0.27 m ahead of the base, looking along +x (pitch set by CameraConfig) -->
      <site name="camera" pos="0.27 0 0.03"/>

      <body name="FL_HIP" pos="0.1745 0.062 0">
        <inertial pos="-0.00601 -0.0066532 0.00034295" mass="0.55" diaginertia="0.0003949 0.0004028 0.0004472"/>
        <joint name="FL_HipX" class="hipx"/>
        <geom class="visual" type="capsule" size="0.04 0.035" pos="0 0.05 0" zaxis="0 1 0"/>
        <body name="FL_THIGH" pos="0 0.09735 0">
          <inertial pos="-0.0052817 -0.014632 -0.042672" mass="0.86" diaginertia="0.005736 0.00496 0.001436"/>
          <joint name="FL_HipY" class="hipy"/>
          <geom class="visual" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <geom name="FL_thigh_col" class="body_col" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <!-- the thigh as a capsule down to the knee, for collision "legs": capsule-hfield is
               cheaper than box-hfield (GJK) in MJX, and the box leaves the knee uncovered -->
          <geom name="FL_thigh_cap" class="shank_col" size="0.022" fromto="-0.015 0 0 -0.005 0 -0.2"/>
          <body name="FL_SHANK" pos="0 0 -0.2">
            <inertial pos="0.0064794 0 -0.12157" mass="0.153" diaginertia="0.00089039 0.00090672 3.1266e-05"/>
            <joint name="FL_Knee" class="knee"/>
            <geom class="visual" type="capsule" size="0.015" fromto="0.005 0 -0.01 0.012 0 -0.185"/>
            <geom name="FL_shank_col" class="shank_col" size="0.015" fromto="0.005 0 -0.03 0.012 0 -0.165"/>
            <body name="FL_FOOT" pos="0 0 -0.21012">
              <inertial pos="0 0 0" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>
              <geom name="FL_foot" class="foot"/>
              <site name="FL_foot" pos="0 0 0"/>
            </body>
          </body>
        </body>
      </body>

      <body name="FR_HIP" pos="0.1745 -0.062 0">
        <inertial pos="-0.010579 0.011358 0.00048546" mass="0.55" diaginertia="0.0004472 0.0004028 0.0003949"/>
        <joint name="FR_HipX" class="hipx"/>
        <geom class="visual" type="capsule" size="0.04 0.035" pos="0 -0.05 0" zaxis="0 1 0"/>
        <body name="FR_THIGH" pos="0 -0.09735 0">
          <inertial pos="-0.0039245 0.025256 -0.025146" mass="0.86" diaginertia="0.005736 0.00496 0.001436"/>
          <joint name="FR_HipY" class="hipy"/>
          <geom class="visual" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <geom name="FR_thigh_col" class="body_col" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <!-- the thigh as a capsule down to the knee, for collision "legs": capsule-hfield is
               cheaper than box-hfield (GJK) in MJX, and the box leaves the knee uncovered -->
          <geom name="FR_thigh_cap" class="shank_col" size="0.022" fromto="-0.015 0 0 -0.005 0 -0.2"/>
          <body name="FR_SHANK" pos="0 0 -0.2">
            <inertial pos="0.0064794 0 -0.12157" mass="0.153" diaginertia="0.00089039 0.00090672 3.1266e-05"/>
            <joint name="FR_Knee" class="knee"/>
            <geom class="visual" type="capsule" size="0.015" fromto="0.005 0 -0.01 0.012 0 -0.185"/>
            <geom name="FR_shank_col" class="shank_col" size="0.015" fromto="0.005 0 -0.03 0.012 0 -0.165"/>
            <body name="FR_FOOT" pos="0 0 -0.21012">
              <inertial pos="0 0 0" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>
              <geom name="FR_foot" class="foot"/>
              <site name="FR_foot" pos="0 0 0"/>
            </body>
          </body>
        </body>
      </body>

      <body name="HL_HIP" pos="-0.1745 0.062 0">
        <inertial pos="0.010905 -0.012636 0.001051" mass="0.55" diaginertia="0.0003949 0.0004028 0.0004472"/>
        <joint name="HL_HipX" class="hipx"/>
        <geom class="visual" type="capsule" size="0.04 0.035" pos="0 0.05 0" zaxis="0 1 0"/>
        <body name="HL_THIGH" pos="0 0.09735 0">
          <inertial pos="-0.0057137 -0.014631 -0.042453" mass="0.86" diaginertia="0.005736 0.00496 0.001436"/>
          <joint name="HL_HipY" class="hipy"/>
          <geom class="visual" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <geom name="HL_thigh_col" class="body_col" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <!-- the thigh as a capsule down to the knee, for collision "legs": capsule-hfield is
               cheaper than box-hfield (GJK) in MJX, and the box leaves the knee uncovered -->
          <geom name="HL_thigh_cap" class="shank_col" size="0.022" fromto="-0.015 0 0 -0.005 0 -0.2"/>
          <body name="HL_SHANK" pos="0 0 -0.2">
            <inertial pos="0.0064794 0 -0.12157" mass="0.153" diaginertia="0.00089039 0.00090672 3.1266e-05"/>
            <joint name="HL_Knee" class="knee"/>
            <geom class="visual" type="capsule" size="0.015" fromto="0.005 0 -0.01 0.012 0 -0.185"/>
            <geom name="HL_shank_col" class="shank_col" size="0.015" fromto="0.005 0 -0.03 0.012 0 -0.165"/>
            <body name="HL_FOOT" pos="0 0 -0.21012">
              <inertial pos="0 0 0" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>
              <geom name="HL_foot" class="foot"/>
              <site name="HL_foot" pos="0 0 0"/>
            </body>
          </body>
        </body>
      </body>

      <body name="HR_HIP" pos="-0.1745 -0.062 0">
        <inertial pos="0.010354 0.011423 0.00049498" mass="0.55" diaginertia="0.0003949 0.0004028 0.0004472"/>
        <joint name="HR_HipX" class="hipx"/>
        <geom class="visual" type="capsule" size="0.04 0.035" pos="0 -0.05 0" zaxis="0 1 0"/>
        <body name="HR_THIGH" pos="0 -0.09735 0">
          <inertial pos="-0.0031903 0.02526 -0.025617" mass="0.86" diaginertia="0.005736 0.00496 0.001436"/>
          <joint name="HR_HipY" class="hipy"/>
          <geom class="visual" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <geom name="HR_thigh_col" class="body_col" type="box" size="0.02 0.0225 0.1" pos="-0.015 0 -0.08"/>
          <!-- the thigh as a capsule down to the knee, for collision "legs": capsule-hfield is
               cheaper than box-hfield (GJK) in MJX, and the box leaves the knee uncovered -->
          <geom name="HR_thigh_cap" class="shank_col" size="0.022" fromto="-0.015 0 0 -0.005 0 -0.2"/>
          <body name="HR_SHANK" pos="0 0 -0.2">
            <inertial pos="0.0064794 0 -0.12157" mass="0.153" diaginertia="0.00089039 0.00090672 3.1266e-05"/>
            <joint name="HR_Knee" class="knee"/>
            <geom class="visual" type="capsule" size="0.015" fromto="0.005 0 -0.01 0.012 0 -0.185"/>
            <geom name="HR_shank_col" class="shank_col" size="0.015" fromto="0.005 0 -0.03 0.012 0 -0.165"/>
            <body name="HR_FOOT" pos="0 0 -0.21012">
              <inertial pos="0 0 0" mass="0.02" diaginertia="1e-6 1e-6 1e-6"/>
              <geom name="HR_foot" class="foot"/>
              <site name="HR_foot" pos="0 0 0"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <motor name="FL_HipX" joint="FL_HipX" class="hipx"/>
    <motor name="FL_HipY" joint="FL_HipY" class="hipy"/>
    <motor name="FL_Knee" joint="FL_Knee" class="knee"/>
    <motor name="FR_HipX" joint="FR_HipX" class="hipx"/>
    <motor name="FR_HipY" joint="FR_HipY" class="hipy"/>
    <motor name="FR_Knee" joint="FR_Knee" class="knee"/>
    <motor name="HL_HipX" joint="HL_HipX" class="hipx"/>
    <motor name="HL_HipY" joint="HL_HipY" class="hipy"/>
    <motor name="HL_Knee" joint="HL_Knee" class="knee"/>
    <motor name="HR_HipX" joint="HR_HipX" class="hipx"/>
    <motor name="HR_HipY" joint="HR_HipY" class="hipy"/>
    <motor name="HR_Knee" joint="HR_Knee" class="knee"/>
  </actuator>
</mujoco>
