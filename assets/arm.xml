<mujoco model="arm2dof">
  <!-- 2-link planar arm of docs/spec.md §2. Geometry here must equal arm_idp.world.scene.ArmConfig
       (tests/test_assets.py checks it). Every scene is this file, its comments stripped, plus
       obstacle bodies. -->
  <compiler angle="radian" autolimits="true"/>

  <option timestep="0.002" integrator="implicitfast"/>

  <visual>
    <global offwidth="256" offheight="256"/>
  </visual>

  <default>
    <default class="arm">
      <joint type="hinge" axis="0 0 1" damping="0.1"/>
      <position kp="20" kv="1"/>
      <!-- group 1 = ARM_GROUP; contype 1 / conaffinity 0: the arm only touches obstacles -->
      <geom type="capsule" size="0.01" contype="1" conaffinity="0" group="1" density="1000"
        rgba="0.85 0.45 0.15 1"/>
      <site group="1" size="0.005" rgba="0.1 0.1 0.9 1"/>
    </default>
    <default class="obstacle">
      <!-- group 2 = OBSTACLE_GROUP; contype 0 / conaffinity 1: obstacles never touch each other -->
      <geom type="mesh" contype="0" conaffinity="1" group="2" rgba="0.3 0.3 0.3 1"/>
    </default>
  </default>

  <worldbody>
    <!-- orthographic: fovy is the view height in metres, so 2 covers y in [-1, 1]; a square
         image then covers [-1, 1]^2 with +y up and +x right (docs/spec.md §5) -->
    <camera name="top" pos="0 0 2" projection="orthographic" fovy="2"/>
    <body name="link1" childclass="arm">
      <joint name="joint1"/>
      <geom name="link1" fromto="0 0 0 0.42 0 0"/>
      <body name="link2" pos="0.42 0 0">
        <joint name="joint2"/>
        <geom name="link2" fromto="0 0 0 0.42 0 0"/>
        <site name="tip" pos="0.42 0 0"/>
      </body>
    </body>
  </worldbody>

  <actuator>
    <position class="arm" name="joint1" joint="joint1"/>
    <position class="arm" name="joint2" joint="joint2"/>
  </actuator>

  <keyframe>
    <key name="home" qpos="0 0" ctrl="0 0"/>
  </keyframe>
</mujoco>
