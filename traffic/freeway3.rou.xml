<?xml version="1.0" encoding="UTF-8"?>
<!-- freeway3 demand at its top flow (5400 veh/h in total): 4500 veh/h on the 3-lane mainline
     (10 % leave at the off-ramp) and 900 veh/h from the on-ramp. Downstream of the merge the
     3 lanes carry 1800 veh/h/lane plus the ramp's merging manoeuvres on a 300 m acceleration
     lane, which makes the merge area the bottleneck. Poisson arrivals (period="exp(rate)");
     pipeline.traffic.network draws them from the scenario seed and scales them to
     study.flows_vph. -->
<routes>
    <route id="main" edges="main_0 main_1 main_2 main_3"/>
    <route id="main_exit" edges="main_0 main_1 main_2 ramp_off"/>
    <route id="ramp" edges="ramp_in main_1 main_2 main_3"/>
    <flow id="main" route="main" begin="0" end="7200" period="exp(1.125)" departLane="best" departSpeed="desired"/>
    <flow id="main_exit" route="main_exit" begin="0" end="7200" period="exp(0.125)" departLane="best" departSpeed="desired"/>
    <flow id="ramp" route="ramp" begin="0" end="7200" period="exp(0.25)" departLane="best" departSpeed="desired"/>
</routes>
