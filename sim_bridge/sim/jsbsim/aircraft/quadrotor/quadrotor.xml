<?xml version="1.0"?>
<!--
  PX4 SIH's quadrotor (SIH_VEHICLE_TYPE 0, airframe 10040_sihsim_quadx, PX4 v1.16.0 defaults):
  SIH_MASS 1 kg, SIH_IXX / SIH_IYY 0.025 and SIH_IZZ 0.03 kg m^2, SIH_T_MAX 5 N and SIH_Q_MAX
  0.1 N m per rotor (thrust and yaw torque linear in the rotor command), SIH_L_ROLL / SIH_L_PITCH
  0.2 m, rotor time constant SIH_T_TAU 0.05 s, linear drag SIH_KDV 1 N per m/s of airspeed and
  angular damping SIH_KDW 0.025 N m per rad/s. It hovers at 0.49 of full thrust (MPC_THR_HOVER 0.5).

  The fast inner loops of PX4 run here, inside JSBSim at its own rate, so only the slow loops
  cross the Python boundary:
    attitude P (MC_ROLL_P / MC_PITCH_P 6.5) -> body-rate PID (PX4's MC_*RATE_* defaults; yaw: a rate P
    of bandwidth 10 rad/s) -> torque/thrust
    allocation (quad X, PX4 motor order) -> per-rotor thrust command -> first-order rotor lag.
  Inputs (set from Python): fcs/roll-sp-rad, fcs/pitch-sp-rad, fcs/yaw-rate-sp-rps,
  fcs/thrust-sp (collective, 0..1 of all rotors' maximum), fcs/motor-ok[0..3] (0 = failed).
  Output: fcs/thrust-norm (the collective the rotors really give).

  Structural frame (JSBSim): x aft, y right, z up, metres. Body frame: x forward, y right, z down.
-->
<fdm_config name="quadrotor" version="2.0" release="BETA">
  <fileheader>
    <author>swarm-companion</author>
    <description>PX4 SIH quadrotor X, PX4-like inner loops</description>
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
    <ixx unit="KG*M2">0.025</ixx>
    <iyy unit="KG*M2">0.025</iyy>
    <izz unit="KG*M2">0.03</izz>
    <emptywt unit="KG">1.0</emptywt>
    <location name="CG" unit="M"><x>0</x><y>0</y><z>0</z></location>
  </mass_balance>

  <ground_reactions>
    <!-- four feet 6 cm below the centre of gravity; springs sized for 1 kg -->
    <contact type="STRUCTURE" name="foot_fr">
      <location unit="M"><x>-0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2100</spring_coeff><damping_coeff unit="N/M/SEC">47</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rl">
      <location unit="M"><x>0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2100</spring_coeff><damping_coeff unit="N/M/SEC">47</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_fl">
      <location unit="M"><x>-0.1</x><y>-0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2100</spring_coeff><damping_coeff unit="N/M/SEC">47</damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="foot_rr">
      <location unit="M"><x>0.1</x><y>0.1</y><z>-0.06</z></location>
      <static_friction>0.8</static_friction><dynamic_friction>0.5</dynamic_friction>
      <spring_coeff unit="N/M">2100</spring_coeff><damping_coeff unit="N/M/SEC">47</damping_coeff>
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
    <!-- airframe constants (SIH_*) -->
    <property value="5.0">rotor/t-max-n</property>
    <property value="0.02">rotor/k-moment-m</property>  <!-- SIH_Q_MAX / SIH_T_MAX -->
    <property value="0.2">rotor/arm-m</property>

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
      <!-- PX4's rate controller with its defaults (MC_ROLLRATE_P / _I / _D 0.15 / 0.2 / 0.003, K 1, the same
           for pitch) gives a normalised torque; PX4's allocation (CA_ROTOR*_PX/PY +-1, normalised roll and
           pitch columns) turns 1 into +-0.707 of full thrust on each rotor, which on SIH's rotors
           (SIH_T_MAX 5 N at SIH_L_ROLL 0.2 m) is 2.83 N m. The integrator resets while disarmed. -->
      <fcs_function name="fcs/rate-int-trigger">
        <function><difference><property>fcs/armed</property><value>1</value></difference></function>
      </fcs_function>
      <fcs_function name="fcs/p-err">
        <function><difference><property>fcs/p-sp</property><property>velocities/p-rad_sec</property></difference></function>
      </fcs_function>
      <fcs_function name="fcs/q-err">
        <function><difference><property>fcs/q-sp</property><property>velocities/q-rad_sec</property></difference></function>
      </fcs_function>
      <pid name="fcs/roll-torque-norm">
        <input>fcs/p-err</input><kp>0.15</kp><ki>0.2</ki><kd>0.003</kd>
        <trigger>fcs/rate-int-trigger</trigger>
        <clipto><min>-1</min><max>1</max></clipto>
      </pid>
      <pid name="fcs/pitch-torque-norm">
        <input>fcs/q-err</input><kp>0.15</kp><ki>0.2</ki><kd>0.003</kd>
        <trigger>fcs/rate-int-trigger</trigger>
        <clipto><min>-1</min><max>1</max></clipto>
      </pid>
      <fcs_function name="fcs/tau-x">
        <function><product><value>2.828</value><property>fcs/roll-torque-norm</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/tau-y">
        <function><product><value>2.828</value><property>fcs/pitch-torque-norm</property></product></function>
      </fcs_function>
      <fcs_function name="fcs/tau-z">
        <function><product><value>0.3</value>
          <difference><property>fcs/r-sp</property><property>velocities/r-rad_sec</property></difference>
        </product></function>
      </fcs_function>
      <fcs_function name="fcs/thrust-total-n">
        <function><product><property>fcs/thrust-sp</property><value>4.0</value><property>rotor/t-max-n</property></product></function>
      </fcs_function>
    </channel>

    <!-- allocation, PX4 quad X motor order: 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
         4 rear-right CW. T_i = T/4 + sx*tau_x/(4 L) + sy*tau_y/(4 L) + sz*tau_z/(4 km), as SIH's
         torques: L (-T1 + T2 + T3 - T4), L (T1 - T2 + T3 - T4), km (T1 + T2 - T3 - T4) -->
    <channel name="allocation and motors">
      <fcs_function name="fcs/rotor-cmd-n[0]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[0]</property><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>-0.8</value></quotient>
          <quotient><property>fcs/tau-y</property><value>0.8</value></quotient>
          <quotient><property>fcs/tau-z</property><value>0.08</value></quotient>
        </sum></product></function>
        <clipto><min>0</min><max>5.0</max></clipto>
      </fcs_function>
      <lag_filter name="fcs/rotor-thrust-n[0]">  <!-- SIH_T_TAU 0.05 s -->
        <input>fcs/rotor-cmd-n[0]</input><c1>20</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-cmd-n[1]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[1]</property><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>0.8</value></quotient>
          <quotient><property>fcs/tau-y</property><value>-0.8</value></quotient>
          <quotient><property>fcs/tau-z</property><value>0.08</value></quotient>
        </sum></product></function>
        <clipto><min>0</min><max>5.0</max></clipto>
      </fcs_function>
      <lag_filter name="fcs/rotor-thrust-n[1]">  <!-- SIH_T_TAU 0.05 s -->
        <input>fcs/rotor-cmd-n[1]</input><c1>20</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-cmd-n[2]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[2]</property><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>0.8</value></quotient>
          <quotient><property>fcs/tau-y</property><value>0.8</value></quotient>
          <quotient><property>fcs/tau-z</property><value>-0.08</value></quotient>
        </sum></product></function>
        <clipto><min>0</min><max>5.0</max></clipto>
      </fcs_function>
      <lag_filter name="fcs/rotor-thrust-n[2]">  <!-- SIH_T_TAU 0.05 s -->
        <input>fcs/rotor-cmd-n[2]</input><c1>20</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-cmd-n[3]">
        <function><product><property>fcs/armed</property><property>fcs/motor-ok[3]</property><sum>
          <quotient><property>fcs/thrust-total-n</property><value>4</value></quotient>
          <quotient><property>fcs/tau-x</property><value>-0.8</value></quotient>
          <quotient><property>fcs/tau-y</property><value>-0.8</value></quotient>
          <quotient><property>fcs/tau-z</property><value>-0.08</value></quotient>
        </sum></product></function>
        <clipto><min>0</min><max>5.0</max></clipto>
      </fcs_function>
      <lag_filter name="fcs/rotor-thrust-n[3]">  <!-- SIH_T_TAU 0.05 s -->
        <input>fcs/rotor-cmd-n[3]</input><c1>20</c1>
      </lag_filter>
      <fcs_function name="fcs/rotor-thrust-sum-n">
        <function><sum><property>fcs/rotor-thrust-n[0]</property><property>fcs/rotor-thrust-n[1]</property>
          <property>fcs/rotor-thrust-n[2]</property><property>fcs/rotor-thrust-n[3]</property></sum></function>
      </fcs_function>
      <fcs_function name="fcs/thrust-norm">
        <function><quotient><property>fcs/rotor-thrust-sum-n</property><value>20.0</value></quotient></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-tau-x">
        <function><product><property>rotor/arm-m</property><sum>
          <product><value>-1</value><property>fcs/rotor-thrust-n[0]</property></product><property>fcs/rotor-thrust-n[1]</property>
          <property>fcs/rotor-thrust-n[2]</property><product><value>-1</value><property>fcs/rotor-thrust-n[3]</property></product>
        </sum></product></function>
      </fcs_function>
      <fcs_function name="fcs/rotor-tau-y">
        <function><product><property>rotor/arm-m</property><sum>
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
    <!-- SIH's aerodynamics: linear drag SIH_KDV 1 N per m/s of airspeed (body axes, wind included),
         in lbf per ft/s: 1 * 0.3048 * 0.224809; angular damping SIH_KDW 0.025 N m per rad/s, in lbf ft -->
    <force name="drag-u" frame="BODY">
      <function><product><value>-0.0685218</value><property>velocities/u-aero-fps</property></product></function>
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </force>
    <force name="drag-v" frame="BODY">
      <function><product><value>-0.0685218</value><property>velocities/v-aero-fps</property></product></function>
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </force>
    <force name="drag-w" frame="BODY">
      <function><product><value>-0.0685218</value><property>velocities/w-aero-fps</property></product></function>
      <location unit="M"><x>0</x><y>0</y><z>0</z></location>
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </force>
    <moment name="damping-p" frame="BODY">
      <function><product><value>-0.0184391</value><property>velocities/p-rad_sec</property></product></function>
      <direction><x>1</x><y>0</y><z>0</z></direction>
    </moment>
    <moment name="damping-q" frame="BODY">
      <function><product><value>-0.0184391</value><property>velocities/q-rad_sec</property></product></function>
      <direction><x>0</x><y>1</y><z>0</z></direction>
    </moment>
    <moment name="damping-r" frame="BODY">
      <function><product><value>-0.0184391</value><property>velocities/r-rad_sec</property></product></function>
      <direction><x>0</x><y>0</y><z>1</z></direction>
    </moment>
  </external_reactions>

  <aerodynamics>
    <!-- none: SIH's drag is linear (external_reactions above) -->
    <axis name="DRAG"><function><value>0</value></function></axis>
    <axis name="ROLL"><function><value>0</value></function></axis>  <!-- no aerodynamic moments -->
  </aerodynamics>
</fdm_config>
