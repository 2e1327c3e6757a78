<mujoco model="quadrotor_2d">
  <!-- Planar quadrotor of Cao & Coogan (ACC 2023) section V-B, eq. (23).
       Moves in the world (y, z) plane: slide y, slide z, roll hinge about x.
       Unit mass and unit roll inertia: the inputs are the mass-normalised thrust u1 (m/s^2)
       and the roll angular acceleration u2 (rad/s^2). -->
  <compiler angle="radian"/>

  <option timestep="0.001" integrator="RK4" gravity="0 0 -9.81"/>

  <default>
    <default class="quadrotor">
      <joint limited="false" damping="0" armature="0"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="quadrotor" pos="0 0 0" childclass="quadrotor">
      <!-- inertia about the CoM; only the roll (x) entry is used -->
      <inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/>
      <joint name="y" type="slide" axis="0 1 0"/>
      <joint name="z" type="slide" axis="0 0 1"/>
      <joint name="theta" type="hinge" axis="1 0 0"/>
      <site name="thrust" pos="0 0 0" size="0.02"/>
      <geom name="frame" class="visual" type="box" size="0.08 0.45 0.05" rgba="0.2 0.2 0.25 1"/>
      <geom name="rotor_left" class="visual" type="cylinder" pos="0 -0.45 0.08" size="0.18 0.015"
        rgba="0.8 0.2 0.2 0.8"/>
      <geom name="rotor_right" class="visual" type="cylinder" pos="0 0.45 0.08" size="0.18 0.015"
        rgba="0.2 0.2 0.8 0.8"/>
      <camera name="track" mode="trackcom" pos="3.5 0 0.4" xyaxes="0 1 0 0 0 1" fovy="60"/>
    </body>
  </worldbody>

  <actuator>
    <!-- u1: force along the body z axis (-sin theta, cos theta) in (y, z), eq. (23) -->
    <general name="u1" site="thrust" gear="0 0 1 0 0 0" ctrllimited="true" ctrlrange="-40 40"/>
    <!-- u2: roll torque; unit inertia makes it the roll acceleration -->
    <motor name="u2" joint="theta" gear="1" ctrllimited="true" ctrlrange="-6.283185307179586 6.283185307179586"/>
  </actuator>

  <sensor>
    <framepos name="position" objtype="body" objname="quadrotor"/>
  </sensor>
</mujoco>
