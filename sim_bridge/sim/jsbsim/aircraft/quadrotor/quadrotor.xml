<?xml version="1.0"?>
<!--
  A 0.72 kg quadrotor in X configuration, the size of the AscTec Hummingbird the thesis flies
  in SIL (mass 0.716 kg, arm 0.17 m, rotor thrust constant 8.54858e-6 N/(rad/s)^2, moment
  constant 0.016 m, 838 rad/s top rotor speed: 6.0 N per rotor, thrust/weight 3.4).

  The fast inner loops of a PX4-like stack run here, inside JSBSim at its own rate, so only the
  slow loops cross the Python boundary:
    attitude P (MC_ROLL_P / MC_PITCH_P 6.5) -> body-rate P -> torque/thrust allocation (quad X,
    PX4 motor order) -> per-rotor speed command -> first-order motor lag -> thrust k*w^2.
  Inputs (set from Python): fcs/roll-sp-rad, fcs/pitch-sp-rad, fcs/yaw-rate-sp-rps,
  fcs/thrust-sp (collective, 0..1 of all rotors' maximum), fcs/motor-ok[0..3] (0 = failed).
  Outputs: fcs/thrust-norm (collective the rotors really give), fcs/rotor-w[0..3].

  Structural frame (JSBSim): x aft, y right, z up, metres. Body frame: x forward, y right, z down.
-->
<fdm_config name="quadrotor" version="2.0" release="BETA">
  <fileheader>
    <author>swarm-companion</author>
    <description>Quadrotor X, Hummingbird-sized, PX4-like inner loops</description>
  </fileheader>

  <metrics>
    <wingarea unit="M2">0.05</wingarea>  <!-- frontal area for drag -->
    <wingspan unit="M">0.5</wingspan>
    <chord unit="M">0.1</chord>
    <location name="AERORP" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="EYEPOINT" unit="M"><x>0</x><y>0</y><z>0</z></location>
    <location name="VRP" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </metrics>

  <mass_balance>
    <ixx unit="KG*M2">0.007</ixx>
    <iyy unit="KG*M2">0.007</iyy>
    <izz unit="KG*M2">0.012</izz>
    <emptywt unit="KG">0.716</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </mass_balance>

  <ground_reactions>
    <!-- four feet 6 cm below the centre of gravity; springs sized for 0.72 kg -->
    <contact type="STRUCTURE" name="foot_fr">
      <location unit="M"><x>-0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">1500</spring_coeff><damping_coeff unit="N/M/SEC">40</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rl">
      <location unit="M"><x>0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">1500</spring_coeff><damping_coeff unit="N/M/SEC">40</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_fl">
      <location unit="M"><x>-0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">1500</spring_coeff><damping_coeff unit="N/M/SEC">40</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rr">
      <location unit="M"><x>0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">1500</spring_coeff><damping_coeff unit="N/M/SEC">40</damping_coeff>
    </contact>
  </ground_reactions>

  <propulsion/>

  <flight_control name="px4-inner-loops">
    <property value="0">fcs/roll-sp-rad</property>
    <property value="0">fcs/pitch-sp-rad</property>
    <property value="0">fcs/yaw-rate-sp-rps</property>
    <property value="0">fcs/thrust-sp</property>
    <property value="0">fcs/armed</property>
    <property value="1">fcs/motor-ok[0]</property>
    <property value="1">fcs/motor-ok[1]</property>
    <property value="1">fcs/motor-ok[2]</property>
    <property value="1">fcs/motor-ok[3]</property>
    <!-- airframe constants, readable from Python -->
    <property value="8.54858e-6">rotor/k-thrust</property>
    <property value="0.016">rotor/k-moment-m</property>
    <property value="838.0">rotor/w-max</property>
    <property value="0.1202">rotor/arm-xy-m</property>  <!-- 0.17 m arm at 45 degrees -->
    <property value="0.716">rotor/mass-kg</property>

    <channel name="attitude and rates">
      <fcs_function name="fcs/p-sp">
        <function><product><value>6.5</value>
          <difference><property>fcs/roll-sp-rad</property><property>attitude/phi-rad</property></difference>
        </product></function>
        <clipto><min>-3.84</min><max>3.84</max></clipto>  <!-- MC_ROLLRATE_MAX 220 deg/s -->
      </fcs_function>
      <fcs_function name="fcs/q-sp">
        <function><product><value>6.5</value>
          <difference><property>fcs/pitch-sp-rad</property><property>attitude/theta-rad</property></difference>
        </product></function>
        <clipto><min>-3.84</min><max>3.84</max></clipto>
      </fcs_function>
      <fcs_function name="fcs/r-sp">
        <function><property>fcs/yaw-rate-sp-rps</property></function>
        <clipto><min>-3.49</min><max>3.49</max></clipto>  <!-- MC_YAWRATE_MAX 200 deg/s -->
      </fcs_function>
      <!-- torque demands, N*m: inertia * rate gain * rate error (rate bandwidth ~20 rad/s) -->
      <fcs_function name="fcs/tau-x">
        <function><product><value>0.14</value>
          <difference><property>fcs/p-sp</property><property>velocities/p-rad_sec</property></difference>
        </product></function>
      </fcs_function>
      <fcs_function name="fcs/tau-y">
        <function><product><value>0.14</value>
          <difference><property>fcs/q-sp</property><property>velocities/q-rad_sec</property></difference>
        </product></function>
      </fcs_function>
      <fcs_function name="fcs/tau-z">
        <function><product><value>0.12</value>
          <difference><property>fcs/r-sp</property><property>velocities/r-rad_sec</property></difference>
        </product></function>
      </fcs_function>
      <fcs_function name="fcs/thrust-total-n">
        <function><product><property>fcs/thrust-sp</property><value>4.0</value>
          <property>rotor/k-thrust</property><property>rotor/w-max</property><property>rotor/w-max</property>
        </product></function>
      </fcs_function>
    </channel>

    <!-- allocation, PX4 quad X motor order: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
         4 rear-right CW. T_i = T/4 + sx*tau_x/(4a) + sy*tau_y/(4a) + sz*tau_z/(4 km) -->
    <channel name="allocation and motors">
      <fcs_function name="fcs/rotor-cmd-n[0]">
        <function><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>-0.4808</value></quotient>
          <quotient><property>fcs/tau-y</property><value>0.4808</value></quotient>
          <quotient><property>fcs/tau-z</property><value>0.064</value></quotient>
        </sum></function>
        <clipto><min>0</min><max>6.003</max></clipto>
      </fcs_function>
      <fcs_function name="fcs/rotor-cmd-n[1]">
        <function><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>0.4808</value></quotient>
          <quotient><property>fcs/tau-y</property><value>-0.4808</value></quotient>
          <quotient><property>fcs/tau-z</property><value>0.064</value></quotient>
        </sum></function>
        <clipto><min>0</min><max>6.003</max></clipto>
      </fcs_function>
      <fcs_function name="fcs/rotor-cmd-n[2]">
        <function><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>0.4808</value></quotient>
          <quotient><property>fcs/tau-y</property><value>0.4808</value></quotient>
          <quotient><property>fcs/tau-z</property><value>-0.064</value></quotient>
        </sum></function>
        <clipto><min>0</min><max>6.003</max></clipto>
      </fcs_function>
      <fcs_function name="fcs/rotor-cmd-n[3]">
        <function><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>-0.4808</value></quotient>
          <quotient><property>fcs/tau-y</property><value>-0.4808</value></quotient>
          <quotient><property>fcs/tau-z</property><value>-0.064</value></quotient>
        </sum></function>
        <clipto><min>0</min><max>6.003</max></clipto>
      </fcs_function>
      <fcs_function name="fcs/rotor-w-cmd[0]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[0]</property>
          <sqrt><quotient><property>fcs/rotor-cmd-n[0]</property><property>rotor/k-thrust</property></quotient></sqrt>
        </product></function>
      </fcs_function>
      <lag_filter name="fcs/rotor-w[0]">  <!-- motor + propeller spin-up, tau 20 ms -->
        <input>fcs/rotor-w-cmd[0]</input><c1>50</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-thrust-n[0]">
        <function><product><property>rotor/k-thrust</property><property>fcs/rotor-w[0]</property><property>fcs/rotor-w[0]</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-w-cmd[1]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[1]</property>
          <sqrt><quotient><property>fcs/rotor-cmd-n[1]</property><property>rotor/k-thrust</property></quotient></sqrt>
        </product></function>
      </fcs_function>
      <lag_filter name="fcs/rotor-w[1]">  <!-- motor + propeller spin-up, tau 20 ms -->
        <input>fcs/rotor-w-cmd[1]</input><c1>50</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-thrust-n[1]">
        <function><product><property>rotor/k-thrust</property><property>fcs/rotor-w[1]</property><property>fcs/rotor-w[1]</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-w-cmd[2]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[2]</property>
          <sqrt><quotient><property>fcs/rotor-cmd-n[2]</property><property>rotor/k-thrust</property></quotient></sqrt>
        </product></function>
      </fcs_function>
      <lag_filter name="fcs/rotor-w[2]">  <!-- motor + propeller spin-up, tau 20 ms -->
        <input>fcs/rotor-w-cmd[2]</input><c1>50</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-thrust-n[2]">
        <function><product><property>rotor/k-thrust</property><property>fcs/rotor-w[2]</property><property>fcs/rotor-w[2]</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-w-cmd[3]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[3]</property>
          <sqrt><quotient><property>fcs/rotor-cmd-n[3]</property><property>rotor/k-thrust</property></quotient></sqrt>
        </product></function>
      </fcs_function>
      <lag_filter name="fcs/rotor-w[3]">  <!-- motor + propeller spin-up, tau 20 ms -->
        <input>fcs/rotor-w-cmd[3]</input><c1>50</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-thrust-n[3]">
        <function><product><property>rotor/k-thrust</property><property>fcs/rotor-w[3]</property><property>fcs/rotor-w[3]</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-thrust-sum-n">
        <function><sum><property>fcs/rotor-thrust-n[0]</property><property>fcs/rotor-thrust-n[1]</property>
          <property>fcs/rotor-thrust-n[2]</property><property>fcs/rotor-thrust-n[3]</property></sum></function>
      </fcs_function>
      <fcs_function name="fcs/thrust-norm">
        <function><quotient><property>fcs/rotor-thrust-sum-n</property><value>24.012</value></quotient></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-tau-x">
        <function><product><property>rotor/arm-xy-m</property><sum>
          <product><value>-1</value><property>fcs/rotor-thrust-n[0]</property></product><property>fcs/rotor-thrust-n[1]</property>
          <property>fcs/rotor-thrust-n[2]</property><product><value>-1</value><property>fcs/rotor-thrust-n[3]</property></product>
        </sum></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-tau-y">
        <function><product><property>rotor/arm-xy-m</property><sum>
          <property>fcs/rotor-thrust-n[0]</property><product><value>-1</value><property>fcs/rotor-thrust-n[1]</property></product>
          <property>fcs/rotor-thrust-n[2]</property><product><value>-1</value><property>fcs/rotor-thrust-n[3]</property></product>
        </sum></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-tau-z">
        <function><product><property>rotor/k-moment-m</property><sum>
          <property>fcs/rotor-thrust-n[0]</property><property>fcs/rotor-thrust-n[1]</property>
          <product><value>-1</value><property>fcs/rotor-thrust-n[2]</property></product><product><value>-1</value><property>fcs/rotor-thrust-n[3]</property></product>
        </sum></product></function>
      </fcs_function>
    </channel>
  </flight_control>

  <external_reactions>
    <force name="rotors" frame="BODY">
      <function><product><value>0.224809</value><property>fcs/rotor-thrust-sum-n</property></product></function>
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>-1</z></direction>
    </force>
    <moment name="roll" frame="BODY">
      <function><product><value>0.737562</value><property>fcs/rotor-tau-x</property></product></function>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </moment>
    <moment name="pitch" frame="BODY">
      <function><product><value>0.737562</value><property>fcs/rotor-tau-y</property></product></function>
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </moment>
    <moment name="yaw" frame="BODY">
      <function><product><value>0.737562</value><property>fcs/rotor-tau-z</property></product></function>
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
  </external_reactions>

  <aerodynamics>
    <!-- bluff-body drag, opposite the air-relative velocity (this is how wind pushes the vehicle) -->
    <axis name="DRAG">
      <function name="aero/force/drag">
        <product><property>aero/qbar-psf</property><property>metrics/Sw-sqft</property><value>1.0</value></product>
      </function>
    </axis>
    <axis name="ROLL"><function><value>0</value></function></axis>  <!-- no aerodynamic moments -->
  </aerodynamics>
</fdm_config>
