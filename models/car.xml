<mujoco model="car">
  <!-- Car of Cao & Coogan (ACC 2023) section V-A, in the time-rescaled units (k = 10) of
       case_studies.md "Physical scale": a in [-6, 6] m/s^2, delta in [-pi/3, pi/3].
       The chassis frame's origin is the kinematic bicycle's reference point, on the ground,
       l_r = 3.3 m ahead of the rear axle and l_f = 2.2 m behind the front axle (eq. (14)).
       Planar chassis: slide X, slide Y, heave, yaw (no roll or pitch, as the kinematic
       model). Four rolling wheels (spheres, spin hinges); the front wheels are steered by
       stiff position servos with Ackermann angles set by safemm.plants.CarPlant. The
       drive forces (actuators drive_*, along each wheel's heading) are computed by the plant
       every physics step, proportional to the local road friction. -->
  <compiler angle="radian"/>

  <option timestep="0.001" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <default>
    <default class="car">
      <joint damping="0" armature="0" limited="false"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
      </default>
      <default class="tyre">
        <!-- tyres collide only with the road (road patches: contype 0, conaffinity 1) -->
        <geom type="sphere" size="0.35" contype="1" conaffinity="0" condim="3" priority="0"
          friction="1 0.005 0.0001" density="0" group="3" rgba="0.1 0.1 0.1 0.3"/>
      </default>
      <default class="spin">
        <joint type="hinge" axis="0 1 0"/>
      </default>
      <default class="steer">
        <joint type="hinge" axis="0 0 1" limited="true" range="-1.25 1.25"/>
      </default>
      <default class="drive">
        <general ctrllimited="true" ctrlrange="-30000 30000" gear="1 0 0 0 0 0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="chassis" pos="0 0 0" childclass="car">
      <joint name="X" type="slide" axis="1 0 0"/>
      <joint name="Y" type="slide" axis="0 1 0"/>
      <joint name="heave" type="slide" axis="0 0 1"/>
      <joint name="psi" type="hinge" axis="0 0 1"/>
      <!-- 1200 kg body of 6.5 m x 1.8 m; only the mass and the yaw inertia act. Its CoM
           sits 22/1200 m ahead of the reference point so that the whole car's CoM (with
           2 x 25 kg front and 2 x 20 kg rear wheel assemblies) is the reference point. -->
      <inertial pos="0.0183333 0 0.6" mass="1200" diaginertia="600 4500 4500"/>
      <geom name="body" class="visual" type="box" pos="-0.55 0 0.85" size="3.25 0.9 0.35"
        rgba="0.15 0.35 0.75 1"/>
      <geom name="cabin" class="visual" type="box" pos="-0.8 0 1.45" size="1.3 0.8 0.3"
        rgba="0.6 0.75 0.9 0.8"/>
      <geom name="reference_point" class="visual" type="cylinder" pos="0 0 1.76" size="0.15 0.01"
        rgba="1 1 0 1"/>
      <site name="drive_rl" pos="-3.3 0.8 0.35" size="0.05"/>
      <site name="drive_rr" pos="-3.3 -0.8 0.35" size="0.05"/>
      <camera name="track" mode="trackcom" pos="-14 0 10" xyaxes="0 -1 0 0.6 0 0.8" fovy="60"/>
      <camera name="top" mode="track" pos="0 0 25" xyaxes="1 0 0 0 1 0" fovy="60"/>

      <body name="wheel_rl" pos="-3.3 0.8 0.35">
        <inertial pos="0 0 0" mass="20" diaginertia="0.8 1.2 0.8"/>
        <joint name="spin_rl" class="spin"/>
        <geom name="tyre_rl" class="tyre"/>
        <geom name="rim_rl" class="visual" type="cylinder" size="0.35 0.12" euler="1.5708 0 0"
          rgba="0.1 0.1 0.1 1"/>
      </body>
      <body name="wheel_rr" pos="-3.3 -0.8 0.35">
        <inertial pos="0 0 0" mass="20" diaginertia="0.8 1.2 0.8"/>
        <joint name="spin_rr" class="spin"/>
        <geom name="tyre_rr" class="tyre"/>
        <geom name="rim_rr" class="visual" type="cylinder" size="0.35 0.12" euler="1.5708 0 0"
          rgba="0.1 0.1 0.1 1"/>
      </body>
      <body name="steer_fl" pos="2.2 0.8 0.35">
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <joint name="steer_fl" class="steer"/>
        <site name="drive_fl" pos="0 0 0" size="0.05"/>
        <body name="wheel_fl">
          <inertial pos="0 0 0" mass="20" diaginertia="0.8 1.2 0.8"/>
          <joint name="spin_fl" class="spin"/>
          <geom name="tyre_fl" class="tyre"/>
          <geom name="rim_fl" class="visual" type="cylinder" size="0.35 0.12" euler="1.5708 0 0"
            rgba="0.1 0.1 0.1 1"/>
        </body>
      </body>
      <body name="steer_fr" pos="2.2 -0.8 0.35">
        <inertial pos="0 0 0" mass="5" diaginertia="0.05 0.05 0.05"/>
        <joint name="steer_fr" class="steer"/>
        <site name="drive_fr" pos="0 0 0" size="0.05"/>
        <body name="wheel_fr">
          <inertial pos="0 0 0" mass="20" diaginertia="0.8 1.2 0.8"/>
          <joint name="spin_fr" class="spin"/>
          <geom name="tyre_fr" class="tyre"/>
          <geom name="rim_fr" class="visual" type="cylinder" size="0.35 0.12" euler="1.5708 0 0"
            rgba="0.1 0.1 0.1 1"/>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <!-- steering servos: about 300 rad/s natural frequency, critically damped -->
    <position name="steer_fl" joint="steer_fl" kp="80000" kv="520" ctrllimited="true"
      ctrlrange="-1.25 1.25"/>
    <position name="steer_fr" joint="steer_fr" kp="80000" kv="520" ctrllimited="true"
      ctrlrange="-1.25 1.25"/>
    <!-- drive forces (N) along each wheel's heading, set by the plant every physics step -->
    <general name="drive_fl" class="drive" site="drive_fl"/>
    <general name="drive_fr" class="drive" site="drive_fr"/>
    <general name="drive_rl" class="drive" site="drive_rl"/>
    <general name="drive_rr" class="drive" site="drive_rr"/>
  </actuator>
</mujoco>
