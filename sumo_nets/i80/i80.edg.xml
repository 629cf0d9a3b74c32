<?xml version="1.0" encoding="UTF-8"?>
<!-- Node line = LEFT road edge (spreadType right): lanes lie to the right of travel.
     SUMO lane index 0 is the RIGHTMOST lane. lagat.* params are read by sim_bridge/network.py. -->
<edges>
    <edge id="i_m1" from="i0" to="i1" numLanes="6" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="6"/>
        </lane>
        <lane index="1">
            <param key="lagat.ngsim_lane_id" value="5"/>
        </lane>
        <lane index="2">
            <param key="lagat.ngsim_lane_id" value="4"/>
        </lane>
        <lane index="3">
            <param key="lagat.ngsim_lane_id" value="3"/>
        </lane>
        <lane index="4">
            <param key="lagat.ngsim_lane_id" value="2"/>
        </lane>
        <lane index="5">
            <param key="lagat.ngsim_lane_id" value="1"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="i_on" from="i0r" to="i1" numLanes="1" speed="29.06" width="3.66" shape="0,-21.96 120,-21.96">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="7"/>
            <param key="lagat.role" value="onramp"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="i_m2" from="i1" to="i2" numLanes="7" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="7"/>
            <param key="lagat.role" value="onramp"/>
        </lane>
        <lane index="1">
            <param key="lagat.ngsim_lane_id" value="6"/>
        </lane>
        <lane index="2">
            <param key="lagat.ngsim_lane_id" value="5"/>
        </lane>
        <lane index="3">
            <param key="lagat.ngsim_lane_id" value="4"/>
        </lane>
        <lane index="4">
            <param key="lagat.ngsim_lane_id" value="3"/>
        </lane>
        <lane index="5">
            <param key="lagat.ngsim_lane_id" value="2"/>
        </lane>
        <lane index="6">
            <param key="lagat.ngsim_lane_id" value="1"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="i_m3" from="i2" to="i3" numLanes="6" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="6"/>
        </lane>
        <lane index="1">
            <param key="lagat.ngsim_lane_id" value="5"/>
        </lane>
        <lane index="2">
            <param key="lagat.ngsim_lane_id" value="4"/>
        </lane>
        <lane index="3">
            <param key="lagat.ngsim_lane_id" value="3"/>
        </lane>
        <lane index="4">
            <param key="lagat.ngsim_lane_id" value="2"/>
        </lane>
        <lane index="5">
            <param key="lagat.ngsim_lane_id" value="1"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
</edges>
