<!-- caldec's cart-pole swing-up, written for the paper's Cartpole task (PETS, Chua et al.
     2018): the pole hangs down at hinge angle 0 and must be swung up to angle pi, where its
     tip is 0.6 m above the rail. Masses come from the geoms (density 1000). -->
<mujoco model="caldec cartpole swing-up">
  <compiler inertiafromgeom="true"/>
  <default>
    <joint armature="0" damping="0.1"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1" rgba="0.7 0.7 0 1"/>
  </default>
  <option gravity="0 0 -9.81" integrator="RK4" timestep="0.01"/>
  <worldbody>
    <geom name="rail" pos="0 0 0" quat="0.707 0 0.707 0" rgba="0.3 0.3 0.7 1" size="0.02 2.5"
          type="capsule"/>
    <body name="cart" pos="0 0 0">
      <joint axis="1 0 0" limited="true" name="slider" pos="0 0 0" range="-2.5 2.5" type="slide"/>
      <geom name="cart" pos="0 0 0" quat="0.707 0 0.707 0" size="0.1 0.1" type="capsule"/>
      <body name="pole" pos="0 0 0">
        <joint axis="0 1 0" name="hinge" pos="0 0 0" type="hinge" limited="false"/>
        <geom fromto="0 0 0 0.001 0 -0.6" name="cpole" rgba="0 0.7 0.7 1" size="0.03 0.3"
              type="capsule"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-3 3" gear="30" joint="slider" name="slide"/>
  </actuator>
</mujoco>
