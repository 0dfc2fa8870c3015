"""Idle gaps on the GPU stream of a trace: where the device waits, and after what."""
import gzip, json, collections, sys
tr = json.load(gzip.open(sys.argv[1])); calls = int(sys.argv[2]) if len(sys.argv) > 2 else 3
hlo = sys.argv[3] if len(sys.argv) > 3 else None
ev = tr['traceEvents'] if isinstance(tr, dict) else tr
pids = {e['pid']: e.get('args', {}).get('name', '') for e in ev if e.get('ph') == 'M' and e.get('name') == 'process_name'}
gpu = sorted([e for e in ev if e.get('ph') == 'X' and '/device:GPU' in pids.get(e['pid'], '')], key=lambda e: e['ts'])
src = {}
if hlo:
    sys.path.insert(0, 'scripts'); import profile_iteration as pi
    text = gzip.open(hlo, 'rt').read(); ins = pi.hlo_instructions(text)
    src = {k: (pi.frame_text(v['stack'][0]) if v['stack'] else '') for k, v in ins.items()}
def label(e):
    op = (e.get('args') or {}).get('hlo_op', '')
    return f"{e['name'][:24]}|{op}|{src.get(op, '')}"
span = gpu[-1]['ts'] + gpu[-1]['dur'] - gpu[0]['ts']
busy = sum(e['dur'] for e in gpu)
after_kind = collections.Counter(); after = collections.Counter(); before_n = collections.Counter()
gaps = []
for a, b in zip(gpu, gpu[1:]):
    g = b['ts'] - (a['ts'] + a['dur'])
    if g <= 0: continue
    gaps.append(g)
    kind = 'after D2H' if a['name'] == 'MemcpyD2H' else ('after D2D' if a['name'] == 'MemcpyD2D' else 'after kernel')
    after_kind[kind] += g
    before_n[kind] += 1
    after[label(a) if kind != 'after kernel' or g > 20 else 'small gaps (<=20us) after kernels'] += g
print(f"span {span/calls/1e3:.3f} ms/call, busy {busy/calls/1e3:.3f}, idle {(span-busy)/calls/1e3:.3f}")
for k, v in after_kind.items(): print(f"  {k}: {v/calls/1e3:.3f} ms/call in {before_n[k]/calls:.0f} gaps")
print("largest idle, by the event before the gap:")
for k, v in after.most_common(25): print(f"  {v/calls:8.1f} us  {k}")
d2h = [e for e in gpu if e['name'] == 'MemcpyD2H']
print('D2H per call', len(d2h)/calls, 'D2D per call', sum(e['name']=='MemcpyD2D' for e in gpu)/calls,
      'D2D us/call', sum(e['dur'] for e in gpu if e['name']=='MemcpyD2D')/calls)
