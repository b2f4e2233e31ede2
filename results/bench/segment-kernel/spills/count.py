"""Local-memory traffic of the segment kernel's SASS, by region: the slot loop's every-slot path, the
horizon branch (the loop's longest forward conditional jump), and outside the loop (once a program).

    python results/bench/segment-kernel/spills/count.py NAME...   # reads NAME.sass (cuobjdump -sass)
"""
import re, sys, json
out = {}
for name in sys.argv[1:]:
    ins = []
    for line in open(name + ".sass"):
        m = re.match(r"\s*/\*([0-9a-f]+)\*/\s+(.*?);", line)
        if m: ins.append((int(m.group(1), 16), m.group(2)))
    jumps = [(a, int(t, 16), s) for a, s in ins for t in re.findall(r"@!?U?P\d\s+BRA\s+(?:`\()?0x([0-9a-f]+)", s)]
    back, loop0 = max(((a, t) for a, t, s in jumps if t < a), key=lambda x: x[0] - x[1])
    forward = [(a, t) for a, t, s in jumps if loop0 <= a < back and t > a]
    br0, br1 = max(forward, key=lambda x: x[1] - x[0]) if forward else (0, 0)  # none: the branch was folded
    c = {k: dict(STL=0, LDL=0, instructions=0) for k in ("every slot", "horizon branch", "outside the loop")}
    for a, s in ins:
        k = "horizon branch" if br0 < a < br1 else "every slot" if loop0 <= a <= back else "outside the loop"
        c[k]["instructions"] += 1
        c[k]["STL"] += "STL" in s
        c[k]["LDL"] += "LDL" in s
    out[name] = c
    print(name, json.dumps(c))
