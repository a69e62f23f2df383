"""The degraded-run verdict of `geonn-ros run`, from the nodes' own summaries: what made a run
degraded (:func:`degradation`), what its recording lost (:func:`recording_losses`), which nodes the
machine starved of CPU in real time (:func:`starvation`), the fault events that took effect, and the
one-line descriptions run prints for them. Pure functions of the summaries (plant.json, leader.json,
agent_<i>.json) and, for the losses, the recording.
"""
from __future__ import annotations

from .realtime import TIMING_NOT_DEGRADATION, starved


def degradation(plant: dict, agents: list[dict], duplicate_publishers: dict, realtime: bool) -> dict:
    """What made the run degraded (empty: clean): kind -> {agent id / topic / node: count or True}.

    Read from the plant's summary (``missed_steps``: zero wrenches after a timeout, lockstep
    only; ``rejected_wrenches``), each agent's (``bad_input_steps``), the run's own publisher
    check, and any ``degraded`` object the plant or an agent writes (its keys taken as they are:
    a dict of counts, a list of names, a number or a flag of that node). In real time a late
    wrench (overtaken by a newer one) or a missed deadline is timing, not a fault.
    """
    out: dict[str, dict] = {}

    def add(kind, name, n):
        if realtime and kind in TIMING_NOT_DEGRADATION:
            return
        if n is True or (isinstance(n, (int, float)) and not isinstance(n, bool) and n > 0):
            entry = out.setdefault(kind, {})
            old = entry.get(str(name))
            if old is None or old is True:
                entry[str(name)] = n
            elif n is not True:
                entry[str(name)] = max(old, n)                 # a count wins over a flag
    if not realtime:                                       # real time holds the last wrench: not a zero
        for i, n in (plant.get('missed_steps') or {}).items():
            add('zero_wrench_steps', i, n)
    for i, n in (plant.get('rejected_wrenches') or {}).items():
        add('rejected_wrenches', i, n)
    for a in agents:
        add('bad_input_steps', a.get('id'), a.get('bad_input_steps') or 0)
    for topic, n in duplicate_publishers.items():
        add('duplicate_publishers', topic, n)
    for source, obj in [('plant', plant.get('degraded'))] + [(a.get('id'), a.get('degraded')) for a in agents]:
        for kind, v in (obj or {}).items() if isinstance(obj, dict) else ():
            if isinstance(v, dict):                         # the plant's: by agent; an agent's: by reason
                for name, n in v.items():
                    add(kind, name if source == 'plant' else f'{source} {name}', n)
            elif isinstance(v, (list, tuple)):
                for name in v:
                    add(kind, name, True)
            else:
                add(kind, source, v)
    return out


def recording_losses(record_path, published: dict) -> dict:
    """Topic -> messages its publishers published that the recording does not hold (empty: none
    lost, or nothing to compare). A recorder that falls more than its queue (QoS depth) behind the
    graph loses the oldest samples: real time cannot wait for it, so the loss is counted, never silent."""
    if record_path is None or not published:
        return {}
    from .bag import BagError, BagReader
    try:
        reader = BagReader(str(record_path))
        try:
            held = reader.message_counts()
        finally:
            reader.close()
    except (BagError, OSError, ValueError):
        return {}                                    # unreadable: the recorder's own failure says why
    return {t: n - held.get(t, 0) for t, n in published.items() if n > held.get(t, 0)}


def starvation(plant: dict, leader: dict | None, agents: list[dict], period_s: float) -> dict:
    """Real time: the nodes the rest of the machine starved (``realtime.starved``: a run-queue wait
    longer than a control period at once, or > 5 % of the run) -> their ``cpu_wait_max_ms`` and
    ``cpu_wait_s``. Measured by each node on its own ticks (``realtime.CpuWait``); empty when
    nothing starved or the kernel does not say."""
    wall = plant.get('wall_s')
    nodes = [('plant', (plant.get('timing') or {})), ('leader', leader or {})]
    nodes += [(f"agent_{a.get('id')}", a) for a in agents]
    return {name: {k: t.get(k) for k in ('cpu_wait_max_ms', 'cpu_wait_s')}
            for name, t in nodes if starved(t, period_s, wall)}


def describe_starvation(starving: dict) -> str:
    worst = max(starving, key=lambda n: starving[n]['cpu_wait_max_ms'] or 0.0)
    w = starving[worst]
    others = [n for n in starving if n != worst]
    return (f"the machine starved the graph of CPU: {worst} waited {w['cpu_wait_max_ms']:.0f} ms at once for a "
            f"core ({w['cpu_wait_s'] or 0:.2f} s in all)" + (f", {names(others)} too" if others else '')
            + "; that is CPU contention (the machine's other work, or the graph's own nodes on too few cores), "
              'not the control law: try --rt-priority 10, a longer control period (dt) or a quieter machine')


def describe_degradation(degraded: dict) -> str:
    parts = []
    for kind, entries in degraded.items():
        items = ', '.join(name if n is True else f'{name}: {n:g}' for name, n in entries.items())
        parts.append(f'{kind.replace("_", " ")} {{{items}}}')
    return '; '.join(parts)


def published_counts(plant: dict, leader: dict, agents: list[dict]) -> dict:
    """Topic -> messages its publisher published (each node counts its own), to hold against a recording."""
    out = dict(plant.get('published') or {})
    out.update(leader.get('published') or {})
    for a in agents:
        for topic, n in (a.get('published') or {}).items():
            out[topic] = out.get(topic, 0) + n                # /diagnostics: every agent publishes on it
    return out


def fault_events(plant: dict, agents=()) -> dict:
    """The events that took effect (docs/DESIGN.md section 5.9), from the plant's summary (faults,
    disturbances) and the agents' (gains; taken out of their entries): ``events`` (each with its kind,
    source, step and time, by time) and ``poked``, the number set while the run went on (``ros2 param
    set /plant fault``, ``geonn-ros fault``, an agent's ``gains``). A poked run is not degraded: its
    metrics are those of ``geonn-ros sim --events-from`` its recording, not of its scenario alone."""
    events = list(plant.get('events') or [])
    live = int(plant.get('live_events') or 0)
    for a in agents:
        events += a.pop('events', None) or []
        live += int(a.pop('live_events', None) or 0)
    if not events:
        return {}
    events.sort(key=lambda e: e.get('t', 0.0))
    return {'events': events, **({'poked': live} if live else {})}


def names(nodes: list[str], n: int = 5) -> str:
    """The first ``n`` of ``nodes``, and how many more."""
    return ', '.join(nodes[:n]) + (f' and {len(nodes) - n} more' if len(nodes) > n else '')
