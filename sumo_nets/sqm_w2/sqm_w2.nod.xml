<?xml version="1.0" encoding="UTF-8"?>
<!-- UTE SQM-W-2 (straightened): 386 m, one-way, 5 lanes at the upstream end narrowing to 3; the two extra (rightmost) lanes end at x=150 m and x=260 m. -->
<nodes>
    <node id="w2_0" x="0" y="0"/>
    <node id="w2_1" x="150" y="0"/>
    <node id="w2_2" x="260" y="0"/>
    <node id="w2_3" x="386" y="0"/>
</nodes>
