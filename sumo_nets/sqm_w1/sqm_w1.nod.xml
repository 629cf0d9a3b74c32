<?xml version="1.0" encoding="UTF-8"?>
<!-- UTE SQM-W-1 (straightened): 427 m two-way, 10 lanes at the east end (x=427), 6 at the west end (x=0), 80 km/h. -->
<nodes>
    <node id="e0" x="0" y="-1"/>
    <node id="e1" x="150" y="-1"/>
    <node id="e2" x="280" y="-1"/>
    <node id="e3" x="427" y="-1"/>
    <node id="w0" x="427" y="1"/>
    <node id="w1" x="300" y="1"/>
    <node id="w2" x="170" y="1"/>
    <node id="w3" x="0" y="1"/>
    <node id="w4" x="-200" y="1"/>
</nodes>
