<!--
  Cart-pole for the swing-up task (dimreturn.envs.cartpole).

  Modelled on Brax's envs/assets/inverted_pendulum.xml: the same cart and pole capsules (so the
  same masses from inertiafromgeom: cart 10.47 kg, pole 5.02 kg), the same actuator gear 100.
  Differences, each for the task as the paper's authors defined it on Brax v1's cart-pole:
  - the hinge is unlimited (the pole swings all the way round);
  - the slider range is +-1.5: the episode terminates at |x| > 1, before the limit is reached;
  - ctrlrange [-1, 1] with gear 100: at most 100 N, the authors' thruster strength;
  - no joint damping (their Brax v1 system had none);
  - the pole is exactly vertical at hinge angle 0 (Brax's leans by 1 mm).
-->
<mujoco model="cartpole swingup">
  <compiler inertiafromgeom="true"/>
  <default>
    <joint armature="0" damping="0"/>
    <geom contype="0" conaffinity="0" friction="1 0.1 0.1" rgba="0.4 0.33 0.26 1.0"/>
    <motor ctrlrange="-1 1"/>
  </default>
  <option gravity="0 0 -9.81" timestep="0.02"/>
  <custom>
    <!-- brax custom params, as in inverted_pendulum.xml -->
    <numeric data="10000" name="constraint_stiffness"/>
    <numeric data="10000" name="constraint_limit_stiffness"/>
    <numeric data="0" name="spring_mass_scale"/>
    <numeric data="1" name="spring_inertia_scale"/>
    <numeric data="5" name="solver_maxls"/>
  </custom>
  <worldbody>
    <geom name="rail" pos="0 0 0" quat="0.707 0 0.707 0" size="0.02 1.5" type="capsule" rgba="1 1 1 1"/>
    <body name="cart" pos="0 0 0">
      <joint axis="1 0 0" limited="true" name="slider" pos="0 0 0" range="-1.5 1.5" type="slide"/>
      <geom name="cart" pos="0 0 0" quat="0.707 0 0.707 0" size="0.1 0.1" type="capsule"/>
      <body name="pole" pos="0 0 0">
        <joint axis="0 1 0" limited="false" name="hinge" pos="0 0 0" type="hinge"/>
        <geom fromto="0 0 0 0 0 0.6" name="cpole" size="0.049 0.3" type="capsule"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor ctrllimited="true" ctrlrange="-1 1" gear="100" joint="slider" name="slide"/>
  </actuator>
</mujoco>
