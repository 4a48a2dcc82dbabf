<mujoco model="arm2dof scene">
  <!-- For looking at the arm in the viewer only (python -m mujoco.viewer assets/scene.xml).
       Stored scenes never include this file: Scene.to_mjcf() writes one self-contained string. -->
  <include file="arm.xml"/>

  <visual>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
  </visual>

  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.2 0.3 0.4" rgb2="0.1 0.2 0.3" width="512"
      height="512"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="top" pos="0 0 3" dir="0 0 -1" directional="true"/>
    <!-- group 0, contype 0: the floor touches nothing and is never part of a mask -->
    <geom name="floor" type="plane" size="1 1 0.05" pos="0 0 -0.06" material="grid" contype="0"
      conaffinity="0" group="0"/>
  </worldbody>
</mujoco>
