<?xml version="1.0"?>
<!-- ECoPS UAV motor: an outrunner rated 900 W shaft power (6S, about 40 A), sized generously:
     measured in the sim, level cruise at 18 m/s takes ~22 % throttle and a 3 m/s climb ~52 %.
     Written for this project. -->
<electric_engine name="ecops_electric_900W">
  <power unit="WATTS"> 900.0 </power>
</electric_engine>
