<?xml version="1.0" encoding="UTF-8"?>
<!-- Node line = LEFT road edge (spreadType right): lanes lie to the right of travel.
     SUMO lane index 0 is the RIGHTMOST lane. lagat.* params are read by sim_bridge/network.py. -->
<edges>
    <edge id="w2_a" from="w2_0" to="w2_1" numLanes="5" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="merge"/>
        </lane>
        <lane index="1">
            <param key="lagat.role" value="merge"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="w2_b" from="w2_1" to="w2_2" numLanes="4" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="merge"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="w2_c" from="w2_2" to="w2_3" numLanes="3" speed="22.22" width="3.5">
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
</edges>
