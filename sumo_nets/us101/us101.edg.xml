<?xml version="1.0" encoding="UTF-8"?>
<!-- Node line = LEFT road edge (spreadType right): lanes lie to the right of travel.
     SUMO lane index 0 is the RIGHTMOST lane. lagat.* params are read by sim_bridge/network.py. -->
<edges>
    <edge id="u_m1" from="u0" to="u1" numLanes="5" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="5"/>
        </lane>
        <lane index="1">
            <param key="lagat.ngsim_lane_id" value="4"/>
        </lane>
        <lane index="2">
            <param key="lagat.ngsim_lane_id" value="3"/>
        </lane>
        <lane index="3">
            <param key="lagat.ngsim_lane_id" value="2"/>
        </lane>
        <lane index="4">
            <param key="lagat.ngsim_lane_id" value="1"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="u_on" from="u0r" to="u1" numLanes="1" speed="29.06" width="3.66" shape="0,-18.3 130,-18.3">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="7"/>
            <param key="lagat.role" value="onramp"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="u_m2" from="u1" to="u2" numLanes="6" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="6"/>
            <param key="lagat.role" value="auxiliary"/>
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
    <edge id="u_m3" from="u2" to="u3" numLanes="5" speed="29.06" width="3.66">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="5"/>
        </lane>
        <lane index="1">
            <param key="lagat.ngsim_lane_id" value="4"/>
        </lane>
        <lane index="2">
            <param key="lagat.ngsim_lane_id" value="3"/>
        </lane>
        <lane index="3">
            <param key="lagat.ngsim_lane_id" value="2"/>
        </lane>
        <lane index="4">
            <param key="lagat.ngsim_lane_id" value="1"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
    <edge id="u_off" from="u2" to="u3r" numLanes="1" speed="29.06" width="3.66" shape="375,-18.3 640,-18.3">
        <lane index="0">
            <param key="lagat.ngsim_lane_id" value="8"/>
            <param key="lagat.role" value="offramp"/>
        </lane>
        <param key="lagat.carriageway" value="main"/>
        <param key="lagat.direction" value="1"/>
    </edge>
</edges>
