"""Rewrite the issue-5 snapshot in docs/results.md from benchmarks/refresh_results.sh (run from the repo root)."""
import subprocess, time
out = subprocess.run(["bash", "benchmarks/refresh_results.sh"], capture_output=True, text=True, check=True).stdout
lines = out.splitlines()
i = next(k for k, l in enumerate(lines) if l.startswith("system "))
table = [l for l in lines[i:] if l and not l.startswith("figure:")]
runs = [l for l in table if l.startswith("benchmarks/results/")]
tab = [l for l in table if not l.startswith("benchmarks/results/")]
stamp = time.strftime("%H:%M UTC", time.gmtime())
snap = (f"Snapshot at {stamp} (`physmbrl curves` table, then per run):\n\n```text\n" + "\n".join(tab) +
        "\n```\n\n" + "\n".join(f"- {l.replace('benchmarks/results/', '')}" for l in runs) + "\n")
p = "docs/results.md"
s = open(p).read()
start = s.index("<!-- snapshot: replace with the output of benchmarks/refresh_results.sh -->")
end = s.index("![curves](results/curves_sac_pendulum_acrobot.png)")
s = s[:start] + "<!-- snapshot: replace with the output of benchmarks/refresh_results.sh -->\n" + snap + "\n" + s[end:]
open(p, "w").write(s)
print(snap)
