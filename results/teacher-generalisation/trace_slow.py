"""Trace of the non-ok episodes of a teacher on a scene set (the stall diagnosis of README.md):
per second, its speed, the nearest vehicle within 2 m of its heading line ahead (gap @ speed),
the same for the logged human; then stop signs and signalised lanes ahead in the slow ones.
Run: .venv/bin/python results/teacher-generalisation/trace_slow.py CHECKPOINT womd-v2:val"""
import sys, numpy as np, torch
from opted_sim.scenes.sources import load_scene_set
from opted_sim.bank import pack_scenes
from opted_sim.closed_loop import drive
from opted_sim import metrics
from opted_trainer.evaluate import policy_from_args
import argparse
torch.set_num_threads(1)
ckpt, spec = sys.argv[1], sys.argv[2]
scenes = load_scene_set(spec); bank = pack_scenes(scenes)
policy, cfg = policy_from_args(argparse.Namespace(checkpoint=ckpt, policy='teacher'))
d = drive(bank, policy, cfg)
res = metrics.evaluate_scenes(d.batch, metrics.MetricsConfig())
rows = metrics.scene_rows(d.batch, res, bank.scene_ids, 0.1)
def ahead(i, t, xy, yaw):
    lo, hi = bank.agent_offset[i], bank.agent_offset[i+1]; e = bank.ego_agent[i]
    best = (np.inf, np.nan)
    c, s = np.cos(yaw), np.sin(yaw)
    for a in range(lo, hi):
        if a == e or not bank.agent_valid[a, t]: continue
        dx, dy = bank.agent_xy[a, t] - xy
        x, y = c*dx + s*dy, -s*dx + c*dy
        if 0 < x < 60 and abs(y) < 2.0 and x < best[0]:
            best = (x, float(np.linalg.norm(bank.agent_vel[a, t])))
    return best
for i, r in enumerate(rows):
    if r['outcome'] == 'ok': continue
    print(f"\n{r['scene']} {r['outcome']} score {r['score']:.2f} prog {r['progress']:.2f} cut {r['cut_step']}")
    e = bank.ego_agent[i]
    for t in range(0, min(int(r['cut_step'])+1, 91), 10):
        xy, yw = d.batch.ego_xy[i, t], d.batch.ego_yaw[i, t]
        v = np.linalg.norm(d.batch.ego_xy[i, min(t+1, 90)] - xy) / 0.1
        lxy = bank.agent_xy[e, t]; lv = float(np.linalg.norm(bank.agent_vel[e, t]))
        g, gv = ahead(i, t, xy, yw); lg, lgv = ahead(i, t, lxy, bank.agent_yaw[e, t])
        print(f"  t={t/10:4.1f}s v={v:5.2f} gap={g:5.1f}@{gv:4.1f} | log v={lv:5.2f} gap={lg:5.1f}@{lgv:4.1f}  col={d.batch.collision[i,t]} off={int(d.batch.offroad[i,t])}")

print("\n\n==== road features ahead (0<x<30, |y|<4): S=stop sign, light states of aligned lanes")
def feats(i, t, xy, yaw):
    lo, hi = bank.seg_offset[i], bank.seg_offset[i+1]
    a, b = bank.seg_a[lo:hi], bank.seg_b[lo:hi]; mid = (a + b) / 2 - xy
    c, s = np.cos(yaw), np.sin(yaw)
    x, y = c*mid[:, 0] + s*mid[:, 1], -s*mid[:, 0] + c*mid[:, 1]
    near = (x > -2) & (x < 30) & (np.abs(y) < 4)
    out = []
    for k in np.nonzero(near)[0]:
        ty = bank.seg_type[lo + k]
        if ty == 6: out.append(f'S@{x[k]:.0f}')
        L = bank.seg_light[lo + k]
        if L >= 0:
            d = b[k] - a[k]; ang = np.arctan2(d[1], d[0]) - yaw
            if np.cos(ang) > 0.8: out.append(f'L{int(bank.light_states[L, t])}@{x[k]:.0f}')
    return ' '.join(sorted(set(out)))[:80]
for i, r in enumerate(rows):
    if r['outcome'] != 'slow': continue
    print(f"\n{r['scene']}")
    for t in range(0, 91, 10):
        print(f"  t={t/10:.0f} v={np.linalg.norm(d.batch.ego_xy[i, min(t+1,90)] - d.batch.ego_xy[i,t])/0.1:5.2f} {feats(i, t, d.batch.ego_xy[i,t], d.batch.ego_yaw[i,t])}")
