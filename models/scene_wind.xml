<mujoco model="quadrotor_2d wind scene">
  <!-- Scene of paper section V-B: the quadrotor, a ground at z = -3 (below the safe box,
       whose floor is z = -2), the unsafe pillars and the safe and goal boxes (visual only).
       The wind (g1(z), g2(z)) is applied by safemm.plants.QuadrotorPlant. -->
  <include file="quadrotor_2d.xml"/>

  <statistic center="0 0 4" extent="12"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <global offwidth="1280" offheight="960"/>
  </visual>

  <default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="1" type="box"/>
    </default>
  </default>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.5 0.7 0.9" rgb2="0.9 0.95 1" width="256"
      height="256"/>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.3 0.4 0.3" rgb2="0.35 0.45 0.35"
      width="256" height="256"/>
    <material name="ground" texture="grid" texrepeat="8 8"/>
  </asset>

  <worldbody>
    <light name="sun" pos="10 0 20" dir="-0.5 0 -1" directional="true"/>
    <geom name="ground" type="plane" pos="0 0 -3" size="20 20 0.1" material="ground"
      contype="0" conaffinity="0"/>
    <!-- unsafe boxes (y, z): [-6, -5] x [-1, 10]; [5, 6] x [-1, 10]; [-1, 1] x [4, 7] -->
    <geom name="pillar_left" class="marker" pos="0 -5.5 4.5" size="0.5 0.5 5.5" rgba="0.7 0.2 0.2 0.9"/>
    <geom name="pillar_right" class="marker" pos="0 5.5 4.5" size="0.5 0.5 5.5" rgba="0.7 0.2 0.2 0.9"/>
    <geom name="pillar_middle" class="marker" pos="0 0 5.5" size="0.5 1 1.5" rgba="0.7 0.2 0.2 0.9"/>
    <!-- safe box y in [-5, 5], z in [-2, 0]; goal z in [9, 11] (y in [-5, 5]) -->
    <geom name="safe_box" class="marker" pos="-0.6 0 -1" size="0.01 5 1" rgba="0.2 0.8 0.2 0.3"/>
    <geom name="goal_box" class="marker" pos="-0.6 0 10" size="0.01 5 1" rgba="0.9 0.8 0.1 0.3"/>
  </worldbody>
</mujoco>
