<?xml version="1.0"?>
<!-- ECoPS UAV motor: an outrunner rated 900 W shaft power (6S, about 40 A), sized so that
     the 6.8 kg airframe climbs at about 3 m/s at 18 m/s with ~40 % throttle in cruise.
     Written for this project. -->
<electric_engine name="ecops_electric_900W">
  <power unit="WATTS"> 900.0 </power>
</electric_engine>
