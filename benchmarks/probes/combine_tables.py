"""The before -> after table of docs/calibration.md ("The study against the calibrated baseline")
from two outputs of benchmarks/compare_baselines.py --table: python combine_tables.py BEFORE.md AFTER.md"""
import re, sys
def rows(path):
    out = {}
    for line in open(path):
        m = re.match(r"\| (\w+) \| (\d+) % \| (.*) \|$", line.strip())
        if m:
            out[(m.group(1), int(m.group(2)))] = [c.strip() for c in m.group(3).split("|")]
    return out
b, a = rows(sys.argv[1]), rows(sys.argv[2])
print("| controller | CAVs | supported (veh/h) before → after | travel time vs all-human, normalised: before → after | fleet savings CV / EV / HEV: before → after | CAV over human CV / EV / HEV: before → after |")
print("|---|---|---|---|---|---|")
for (ctl, pen) in sorted(a, key=lambda k: (["mpc", "acc", "cacc"].index(k[0]), k[1])):
    if ctl != "mpc" and pen not in (10, 30, 70, 100):
        continue
    x, y = b.get((ctl, pen)), a[(ctl, pen)]
    f = lambda r, i: r[i] if r else "-"
    print(f"| {ctl} | {pen} % | {f(x,0)} → {y[0]} | {f(x,1)} ({f(x,2)}) → {y[1]} ({y[2]}) | {f(x,3)} → {y[3]} | {f(x,4)} → {y[4]} |")
