<?xml version="1.0" encoding="UTF-8"?>
<!-- Node line = LEFT road edge (spreadType right): lanes lie to the right of travel.
     SUMO lane index 0 is the RIGHTMOST lane. lagat.* params are read by sim_bridge/network.py. -->
<edges>
    <edge id="eb_a" from="e0" to="e1" numLanes="3" speed="22.22" width="3.5">
        <param key="lagat.carriageway" value="eb"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="eb_b" from="e1" to="e2" numLanes="4" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="diverge"/>
        </lane>
        <param key="lagat.carriageway" value="eb"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="eb_c" from="e2" to="e3" numLanes="5" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="diverge"/>
        </lane>
        <lane index="1">
            <param key="lagat.role" value="diverge"/>
        </lane>
        <param key="lagat.carriageway" value="eb"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="wb_a" from="w0" to="w1" numLanes="5" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="merge"/>
        </lane>
        <lane index="1">
            <param key="lagat.role" value="merge"/>
        </lane>
        <param key="lagat.carriageway" value="wb"/>
        <param key="lagat.direction" value="2"/>
    </edge>
    <edge id="wb_b" from="w1" to="w2" numLanes="4" speed="22.22" width="3.5">
        <lane index="0">
            <param key="lagat.role" value="merge"/>
        </lane>
        <param key="lagat.carriageway" value="wb"/>
        <param key="lagat.direction" value="2"/>
    </edge>
    <edge id="wb_c" from="w2" to="w3" numLanes="3" speed="22.22" width="3.5">
        <param key="lagat.carriageway" value="wb"/>
        <param key="lagat.direction" value="2"/>
    </edge>
    <edge id="wb_exit" from="w3" to="w4" numLanes="2" speed="8.33" width="3.5">
        <param key="lagat.carriageway" value="wb"/>
        <param key="lagat.direction" value="2"/>
        <param key="lagat.record" value="0"/>
    </edge>
</edges>
