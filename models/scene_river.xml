<mujoco model="boat river scene">
  <!-- The river of safemm/scenarios/boat.toml: water from the south bank (y = 0) to the
       north bank (y = 10), flowing along +x; the pier at (0, 1.5) where the boat holds
       station, the dock at the north bank, two rocks. Everything here is visual only
       (contype = conaffinity = 0): the scenario's [[unsafe]] boxes are what the planner
       avoids, the rocks and banks below draw them (tests/test_boat_mujoco.py checks they
       agree). The current c(y) is applied by safemm.plants.BoatPlant. -->
  <include file="boat.xml"/>

  <statistic center="3 5 0" extent="14"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.35 0.35 0.35" specular="0 0 0"/>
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
    <texture name="ripples" type="2d" builtin="checker" rgb1="0.16 0.36 0.55" rgb2="0.18 0.4 0.6"
      width="256" height="256"/>
    <material name="water" texture="ripples" texrepeat="10 5"/>
    <material name="grass" rgba="0.3 0.5 0.25 1"/>
    <material name="rock" rgba="0.45 0.42 0.4 1"/>
    <material name="wood" rgba="0.55 0.38 0.22 1"/>
  </asset>

  <worldbody>
    <light name="sun" pos="4 -4 20" dir="0 0.2 -1" directional="true"/>
    <!-- water: x in [-8, 16], y in [0, 10], just below the hull's waterline -->
    <geom name="water" type="plane" pos="4 5 -0.02" size="12 5 0.1" material="water"
      contype="0" conaffinity="0"/>
    <!-- unsafe banks (y only): y <= 0 and y >= 10, drawn 3 m deep -->
    <geom name="bank_south" class="marker" pos="4 -1.5 0.1" size="12 1.5 0.15" material="grass"/>
    <geom name="bank_north" class="marker" pos="4 11.5 0.1" size="12 1.5 0.15" material="grass"/>
    <!-- unsafe rocks (x, y): [3.5, 5] x [3.2, 4.7]; [-2, -0.5] x [6, 7.5] -->
    <geom name="rock_0" class="marker" pos="4.25 3.95 0.2" size="0.75 0.75 0.3" material="rock"/>
    <geom name="rock_1" class="marker" pos="-1.25 6.75 0.2" size="0.75 0.75 0.3" material="rock"/>
    <!-- the pier from the south bank to y = 1.1, beside the station point (0, 1.5) -->
    <geom name="pier" class="marker" pos="-0.6 0.55 0.2" size="0.3 0.55 0.05" material="wood"/>
    <!-- the dock on the north bank, in front of the goal x in [3, 6], y in [8, 9.5] -->
    <geom name="dock" class="marker" pos="4.5 9.8 0.2" size="1.5 0.2 0.05" material="wood"/>
    <!-- safe box x in [-3, 10], y in [0.5, 3]; goal x in [3, 6], y in [8, 9.5] -->
    <geom name="safe_box" class="marker" pos="3.5 1.75 0.01" size="6.5 1.25 0.01"
      rgba="0.2 0.8 0.2 0.25"/>
    <geom name="goal_box" class="marker" pos="4.5 8.75 0.01" size="1.5 0.75 0.01"
      rgba="0.9 0.8 0.1 0.35"/>
  </worldbody>

  <keyframe>
    <!-- at rest at the station point by the pier (the scenario's x0 and safety target) -->
    <key name="pier" qpos="0 1.5" qvel="0 0"/>
  </keyframe>
</mujoco>
