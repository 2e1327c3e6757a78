<mujoco model="car">
  <!-- Car of Cao & Coogan (ACC 2023) section V-A, in the time-rescaled units (k = 10) of
       case_studies.md "Physical scale": a in [-6, 6] m/s^2, delta in [-pi/3, pi/3].
       The chassis frame's origin is the kinematic bicycle's reference point, on the ground,
       l_r = 3.3 m ahead of the rear axle and l_f = 2.2 m behind the front axle (eq. (14)).
       Planar chassis: slide X, slide Y, heave, yaw (no roll or pitch, as the kinematic
       model). Four rolling wheels (spheres, spin hinges) carry the car on the road; the
       front wheels are steered by stiff position servos with Ackermann angles set by
       safemm.plants.CarPlant. The tyre forces in the road plane are stiff velocity servos at
       the four wheel hubs (actuators hub_x_*, hub_y_*, chassis frame; implicit in
       implicitfast): the lateral part is the kinematic bicycle's no-slip constraint (infinite
       cornering stiffness), the longitudinal part the traction controller that realises
       v' = (1 - g(X, Y)) a with g read from the road patch under the reference point. -->
  <compiler angle="radian"/>

  <option timestep="0.001" integrator="implicitfast"/>

  <default>
    <default class="car">
      <joint damping="0" armature="0" limited="false"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
      </default>
      <default class="tyre">
        <!-- tyres collide only with the road (road patches: contype 0, conaffinity 1);
             frictionless contacts that carry the weight (the tyre forces in the road plane
             are the hub servos) -->
        <geom type="sphere" size="0.35" contype="1" conaffinity="0" condim="1" priority="0"
          friction="1 0.005 0.0001" density="0" group="3" rgba="0.1 0.1 0.1 0.3"/>
      </default>
      <default class="spin">
        <joint type="hinge" axis="0 1 0"/>
      </default>
      <default class="steer">
        <joint type="hinge" axis="0 0 1" limited="true" range="-1.25 1.25"/>
      </default>
      <default class="hub">
        <!-- 2e8 N s/m per hub and axis: with four hubs dt kv / mass = 620 at 1 ms (car of
             1290 kg), so a velocity error decays to 0.16 % in one physics step (the damping
             is implicit in implicitfast) -->
        <velocity kv="2e8" ctrllimited="true" ctrlrange="-20 20"/>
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
      <!-- wheel hubs in the chassis frame: where the tyre forces act -->
      <site name="hub_fl" pos="2.2 0.8 0.35" size="0.05"/>
      <site name="hub_fr" pos="2.2 -0.8 0.35" size="0.05"/>
      <site name="hub_rl" pos="-3.3 0.8 0.35" size="0.05"/>
      <site name="hub_rr" pos="-3.3 -0.8 0.35" size="0.05"/>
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
    <!-- steering servos: kv implicit (dt kv = 118 x the steered inertia of 0.85 kg m^2);
         kp = kv / dt makes them deadbeat, settling in about one physics step (CarPlant
         rescales kp when the physics step is not the 1 ms here) -->
    <position name="steer_fl" joint="steer_fl" kp="1e8" kv="1e5" ctrllimited="true"
      ctrlrange="-1.25 1.25"/>
    <position name="steer_fr" joint="steer_fr" kp="1e8" kv="1e5" ctrllimited="true"
      ctrlrange="-1.25 1.25"/>
    <!-- tyre forces: velocity servos (m/s) of each hub along the chassis x and y axes,
         targets set by the plant from the bicycle's no-slip motion -->
    <velocity name="hub_x_fl" class="hub" site="hub_fl" gear="1 0 0 0 0 0"/>
    <velocity name="hub_y_fl" class="hub" site="hub_fl" gear="0 1 0 0 0 0"/>
    <velocity name="hub_x_fr" class="hub" site="hub_fr" gear="1 0 0 0 0 0"/>
    <velocity name="hub_y_fr" class="hub" site="hub_fr" gear="0 1 0 0 0 0"/>
    <velocity name="hub_x_rl" class="hub" site="hub_rl" gear="1 0 0 0 0 0"/>
    <velocity name="hub_y_rl" class="hub" site="hub_rl" gear="0 1 0 0 0 0"/>
    <velocity name="hub_x_rr" class="hub" site="hub_rr" gear="1 0 0 0 0 0"/>
    <velocity name="hub_y_rr" class="hub" site="hub_rr" gear="0 1 0 0 0 0"/>
    <!-- wheel spin (rad/s): the wheels roll at the hub speed along their heading -->
    <velocity name="spin_fl" joint="spin_fl" kv="1e4" ctrllimited="true" ctrlrange="-60 60"/>
    <velocity name="spin_fr" joint="spin_fr" kv="1e4" ctrllimited="true" ctrlrange="-60 60"/>
    <velocity name="spin_rl" joint="spin_rl" kv="1e4" ctrllimited="true" ctrlrange="-60 60"/>
    <velocity name="spin_rr" joint="spin_rr" kv="1e4" ctrllimited="true" ctrlrange="-60 60"/>
  </actuator>
</mujoco>
