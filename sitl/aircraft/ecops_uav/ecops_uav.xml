<?xml version="1.0"?>
<!--
  ECoPS UAV: a generic 6 ft (1.83 m) span, 15 lb (6.8 kg) electric pusher-less tractor
  monoplane standing in for the paper's BAT-class fixed-wing UAV. Written for this project
  (no model file copied); docs/sitl.md explains where every coefficient comes from.

  Conventions (JSBSim structural frame): x aft, y right, z up, metres from the nose.
  Control positions: aileron > 0 rolls right, elevator > 0 is trailing edge down (nose
  down), rudder > 0 yaws the nose right.
-->
<fdm_config name="ecops_uav" version="2.0" release="BETA"
            xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"
            xsi:noNamespaceSchemaLocation="http://jsbsim.sourceforge.net/JSBSim.xsd">

  <fileheader>
    <author>ECoPS companion project</author>
    <description>6 ft span, 15 lb electric fixed-wing UAV (cruise 18 m/s, 12-22 m/s usable)</description>
    <license licenseName="Apache-2.0" licenseURL="https://www.apache.org/licenses/LICENSE-2.0"/>
  </fileheader>

  <metrics>
    <wingarea unit="M2"> 0.70 </wingarea>
    <wingspan unit="M"> 1.83 </wingspan>
    <chord unit="M"> 0.385 </chord>
    <htailarea unit="M2"> 0.12 </htailarea>
    <htailarm unit="M"> 0.85 </htailarm>
    <vtailarea unit="M2"> 0.06 </vtailarea>
    <vtailarm unit="M"> 0.85 </vtailarm>
    <location name="AERORP" unit="M"> <x> 0.42 </x> <y> 0 </y> <z> 0 </z> </location>
    <location name="EYEPOINT" unit="M"> <x> 0.20 </x> <y> 0 </y> <z> 0.05 </z> </location>
    <location name="VRP" unit="M"> <x> 0 </x> <y> 0 </y> <z> 0 </z> </location>
  </metrics>

  <mass_balance>
    <!-- Radii of gyration from typical model-aircraft data: kx ~ 0.25 b/2... see docs -->
    <ixx unit="KG*M2"> 0.70 </ixx>
    <iyy unit="KG*M2"> 0.55 </iyy>
    <izz unit="KG*M2"> 1.15 </izz>
    <ixz unit="KG*M2"> 0.0 </ixz>
    <emptywt unit="KG"> 6.80 </emptywt>
    <location name="CG" unit="M"> <x> 0.42 </x> <y> 0 </y> <z> 0 </z> </location>
  </mass_balance>

  <ground_reactions>
    <contact type="BOGEY" name="NOSE">
      <location unit="M"> <x> 0.08 </x> <y> 0 </y> <z> -0.20 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.03 </rolling_friction>
      <spring_coeff unit="N/M"> 1500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 80 </damping_coeff>
      <max_steer unit="DEG"> 20 </max_steer>
      <brake_group> NONE </brake_group>
      <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="LEFT_MAIN">
      <location unit="M"> <x> 0.48 </x> <y> -0.22 </y> <z> -0.20 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.03 </rolling_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 120 </damping_coeff>
      <max_steer unit="DEG"> 0 </max_steer>
      <brake_group> LEFT </brake_group>
      <retractable> 0 </retractable>
    </contact>
    <contact type="BOGEY" name="RIGHT_MAIN">
      <location unit="M"> <x> 0.48 </x> <y> 0.22 </y> <z> -0.20 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <rolling_friction> 0.03 </rolling_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 120 </damping_coeff>
      <max_steer unit="DEG"> 0 </max_steer>
      <brake_group> RIGHT </brake_group>
      <retractable> 0 </retractable>
    </contact>
    <contact type="STRUCTURE" name="TAIL">
      <location unit="M"> <x> 1.30 </x> <y> 0 </y> <z> 0.0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="LEFT_WINGTIP">
      <location unit="M"> <x> 0.45 </x> <y> -0.915 </y> <z> 0.0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
    <contact type="STRUCTURE" name="RIGHT_WINGTIP">
      <location unit="M"> <x> 0.45 </x> <y> 0.915 </y> <z> 0.0 </z> </location>
      <static_friction> 0.8 </static_friction>
      <dynamic_friction> 0.5 </dynamic_friction>
      <spring_coeff unit="N/M"> 2500 </spring_coeff>
      <damping_coeff unit="N/M/SEC"> 200 </damping_coeff>
    </contact>
  </ground_reactions>

  <propulsion>
    <engine file="ecops_electric_900W">
      <feed>0</feed>
      <thruster file="APC_18x8E">
        <location unit="M"> <x> 0.0 </x> <y> 0 </y> <z> 0 </z> </location>
        <orient unit="DEG"> <roll> 0 </roll> <pitch> 0 </pitch> <yaw> 0 </yaw> </orient>
        <sense> 1 </sense>
        <p_factor> 0.0 </p_factor>
      </thruster>
    </engine>
  </propulsion>

  <flight_control name="ecops_uav">
    <channel name="Surfaces">
      <actuator name="fcs/aileron-actuator">
        <input> fcs/aileron-cmd-norm </input>
        <rate_limit> 4.0 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </actuator>
      <pure_gain name="fcs/aileron-pos-rad">
        <input> fcs/aileron-actuator </input>
        <gain> 0.35 </gain>
        <output> fcs/left-aileron-pos-rad </output>
      </pure_gain>
      <actuator name="fcs/elevator-actuator">
        <input> fcs/elevator-cmd-norm </input>
        <rate_limit> 4.0 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </actuator>
      <pure_gain name="fcs/elevator-pos-rad-gain">
        <input> fcs/elevator-actuator </input>
        <gain> 0.35 </gain>
        <output> fcs/elevator-pos-rad </output>
      </pure_gain>
      <actuator name="fcs/rudder-actuator">
        <input> fcs/rudder-cmd-norm </input>
        <rate_limit> 4.0 </rate_limit>
        <clipto> <min> -1 </min> <max> 1 </max> </clipto>
      </actuator>
      <pure_gain name="fcs/rudder-pos-rad-gain">
        <input> fcs/rudder-actuator </input>
        <gain> 0.35 </gain>
        <output> fcs/rudder-pos-rad </output>
      </pure_gain>
    </channel>
  </flight_control>

  <aerodynamics>
    <axis name="LIFT">
      <function name="aero/force/CL_alpha">
        <description>Lift due to alpha (cambered wing + tail, stall near 15 deg)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar lookup="row">aero/alpha-rad</independentVar>
            <tableData>
              -0.35  -0.45
              -0.22  -0.70
              -0.15  -0.38
               0.00   0.25
               0.20   1.09
               0.26   1.30
               0.30   1.20
               0.40   0.95
               0.60   0.80
               1.57   0.00
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/CL_q">
        <description>Lift due to pitch rate (tail)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>velocities/q-aero-rad_sec</property>
          <property>aero/ci2vel</property>
          <value> 5.0 </value>
        </product>
      </function>
      <function name="aero/force/CL_de">
        <description>Lift due to elevator</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>fcs/elevator-pos-rad</property>
          <value> -0.30 </value>
        </product>
      </function>
    </axis>

    <axis name="DRAG">
      <function name="aero/force/CD0">
        <description>Parasite drag (fuselage, fixed gear, tail, interference)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <value> 0.035 </value>
        </product>
      </function>
      <function name="aero/force/CDi">
        <description>Induced drag, K = 1/(pi e AR), e = 0.75, AR = 4.78</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>aero/cl-squared</property>
          <value> 0.089 </value>
        </product>
      </function>
      <function name="aero/force/CD_stall">
        <description>Extra drag beyond the stall</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <table>
            <independentVar lookup="row">aero/alpha-rad</independentVar>
            <tableData>
              -0.60  0.60
              -0.25  0.05
              -0.20  0.00
               0.26  0.00
               0.40  0.20
               0.60  0.60
               1.57  1.20
            </tableData>
          </table>
        </product>
      </function>
      <function name="aero/force/CD_beta">
        <description>Drag due to sideslip</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <abs><property>aero/beta-rad</property></abs>
          <value> 0.20 </value>
        </product>
      </function>
    </axis>

    <axis name="SIDE">
      <function name="aero/force/CY_beta">
        <description>Side force due to sideslip (fuselage + fin)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>aero/beta-rad</property>
          <value> -0.35 </value>
        </product>
      </function>
      <function name="aero/force/CY_dr">
        <description>Side force due to rudder</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>fcs/rudder-pos-rad</property>
          <value> -0.15 </value>
        </product>
      </function>
    </axis>

    <axis name="ROLL">
      <function name="aero/moment/Cl_beta">
        <description>Dihedral effect</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/beta-rad</property>
          <value> -0.06 </value>
        </product>
      </function>
      <function name="aero/moment/Cl_p">
        <description>Roll damping</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/p-aero-rad_sec</property>
          <value> -0.45 </value>
        </product>
      </function>
      <function name="aero/moment/Cl_r">
        <description>Roll due to yaw rate</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/r-aero-rad_sec</property>
          <value> 0.12 </value>
        </product>
      </function>
      <function name="aero/moment/Cl_da">
        <description>Aileron power</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/left-aileron-pos-rad</property>
          <value> 0.20 </value>
        </product>
      </function>
    </axis>

    <axis name="PITCH">
      <function name="aero/moment/Cm0">
        <description>Zero-alpha pitching moment (cambered wing, tail incidence)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <value> 0.03 </value>
        </product>
      </function>
      <function name="aero/moment/Cm_alpha">
        <description>Static stability (static margin about 20 % of chord)</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>aero/alpha-rad</property>
          <value> -0.90 </value>
        </product>
      </function>
      <function name="aero/moment/Cm_q">
        <description>Pitch damping</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>aero/ci2vel</property>
          <property>velocities/q-aero-rad_sec</property>
          <value> -14.0 </value>
        </product>
      </function>
      <function name="aero/moment/Cm_alphadot">
        <description>Downwash lag</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>aero/ci2vel</property>
          <property>aero/alphadot-rad_sec</property>
          <value> -5.0 </value>
        </product>
      </function>
      <function name="aero/moment/Cm_de">
        <description>Elevator power</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/cbarw-ft</property>
          <property>fcs/elevator-pos-rad</property>
          <value> -1.10 </value>
        </product>
      </function>
    </axis>

    <axis name="YAW">
      <function name="aero/moment/Cn_beta">
        <description>Weathercock stability</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/beta-rad</property>
          <value> 0.07 </value>
        </product>
      </function>
      <function name="aero/moment/Cn_r">
        <description>Yaw damping</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/r-aero-rad_sec</property>
          <value> -0.12 </value>
        </product>
      </function>
      <function name="aero/moment/Cn_p">
        <description>Yaw due to roll rate</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>aero/bi2vel</property>
          <property>velocities/p-aero-rad_sec</property>
          <value> -0.04 </value>
        </product>
      </function>
      <function name="aero/moment/Cn_da">
        <description>Adverse yaw</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/left-aileron-pos-rad</property>
          <value> -0.01 </value>
        </product>
      </function>
      <function name="aero/moment/Cn_dr">
        <description>Rudder power</description>
        <product>
          <property>aero/qbar-psf</property>
          <property>metrics/Sw-sqft</property>
          <property>metrics/bw-ft</property>
          <property>fcs/rudder-pos-rad</property>
          <value> 0.06 </value>
        </product>
      </function>
    </axis>
  </aerodynamics>
</fdm_config>
