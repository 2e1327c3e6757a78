<mujoco model="boat">
  <!-- The boat of the worked user system (safemm.examples.boat): a 40 kg hull on the
       water, planar translation only (slide x downstream, slide y across the river; no
       heave: buoyancy carries the weight; no yaw: the declared model has no heading and the
       azimuth thrusters push along the world axes). The two thrust axes are motors on the
       slides, in newtons (the plant commands mass * (ax, ay)). The water's drag on the
       velocity relative to the current, -hull_drag (v - (c(y), 0)), is not in the XML:
       safemm.plants.BoatPlant writes it to xfrc_applied every physics step with the
       current c(y) of its ground truth. -->
  <compiler angle="radian"/>

  <option timestep="0.01" integrator="RK4"/>

  <custom>
    <!-- linear drag of the hull on its velocity relative to the water (N s/m): 0.5 1/s per
         unit mass on 40 kg (safemm.examples.boat.BoatParams.drag) -->
    <numeric name="hull_drag" data="20"/>
  </custom>

  <default>
    <default class="boat">
      <joint type="slide" limited="false" damping="0" armature="0"/>
      <motor ctrllimited="true" ctrlrange="-60 60" gear="1"/>
      <default class="visual">
        <geom contype="0" conaffinity="0" group="2" density="0"/>
      </default>
    </default>
  </default>

  <worldbody>
    <body name="boat" pos="0 0 0" childclass="boat">
      <!-- 40 kg at the origin of the (x, y) state; the yaw entry is unused (no yaw joint) -->
      <inertial pos="0 0 0" mass="40" diaginertia="1.2 4.0 4.8"/>
      <joint name="x" axis="1 0 0"/>
      <joint name="y" axis="0 1 0"/>
      <site name="hull" pos="0 0 0" size="0.03"/>
      <geom name="hull" class="visual" type="ellipsoid" size="0.6 0.28 0.12" pos="0 0 0.02"
        rgba="0.92 0.92 0.88 1"/>
      <geom name="deck" class="visual" type="box" size="0.3 0.18 0.04" pos="-0.08 0 0.14"
        rgba="0.35 0.45 0.6 1"/>
      <geom name="pod_port" class="visual" type="cylinder" size="0.05 0.08" pos="-0.45 0.16 -0.08"
        rgba="0.2 0.2 0.22 1"/>
      <geom name="pod_starboard" class="visual" type="cylinder" size="0.05 0.08"
        pos="-0.45 -0.16 -0.08" rgba="0.2 0.2 0.22 1"/>
      <camera name="track" mode="trackcom" pos="-4 -6 6" xyaxes="0.83 -0.55 0 0.35 0.53 0.77"
        fovy="60"/>
    </body>
  </worldbody>

  <actuator>
    <!-- thrust along x and y (N): 60 N = a_max 1.5 m/s^2 on 40 kg -->
    <motor name="thrust_x" class="boat" joint="x"/>
    <motor name="thrust_y" class="boat" joint="y"/>
  </actuator>

  <sensor>
    <!-- what safemm.plants.BoatPlant reads: the state (x, y, vx, vy) and the measured
         acceleration (world frame; its z entry holds gravity, which no joint feels) -->
    <jointpos name="pos_x" joint="x"/>
    <jointpos name="pos_y" joint="y"/>
    <jointvel name="vel_x" joint="x"/>
    <jointvel name="vel_y" joint="y"/>
    <framelinacc name="accel" objtype="site" objname="hull"/>
  </sensor>
</mujoco>
