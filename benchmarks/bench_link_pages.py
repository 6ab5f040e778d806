"""What judging a plan's admission before every page costs the boom link's transmit.

The link's transmit (`BoomLink._transmit`) asks `PlanAdmission` again, under the link's
lock, before every page of a plan, so that a transmit thread descheduled mid-plan sends
no page after the plan stopped being admissible (ef4a13c). Before that it judged
admission once per plan and checked only that the plan was still the current one before
each target's pages. This benchmark sends one plan of `--targets` targets (default 16,
the protocol's most) through both, side by side in one run, `--repeats` times each,
interleaved in alternating order: the link's own `_transmit`, and
`transmit_checked_per_record`, the loop as it was before ef4a13c, on the same link. Both
send on python-can's virtual bus (nothing listening) with a clock held still, so the
controller stays heard and every plan stays admissible: both send every page, and the
difference is the checks alone. Also timed: one admission check on its own
(`_still_sendable` under the lock).

Reported: the medians per plan and per page of both, their difference per page and
ratio, and the check's own median. Encoding a page (cantools, the E2E CRC) dominates
both, so on a loaded machine the per-plan medians swing by more than the checks cost:
quote the check's own figure and the ratio, not one plan's time.

    .venv/bin/python benchmarks/bench_link_pages.py [--targets 16] [--repeats 2000]
        [--json OUT] [--results DIR | --no-results]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import uuid
from datetime import UTC, datetime
from pathlib import Path

import can
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_service import commit  # noqa: E402
from machine import describe_machine  # noqa: E402

from edge.boomlink import BoomLink, codec  # noqa: E402
from edge.boomlink.codec import TARGET, encode_target_pages  # noqa: E402
from edge.boomlink.plans import CurrentPlan  # noqa: E402
from edge.config import Config, load_config, merge_tables  # noqa: E402
from edge.model import Plan, ServiceState, Target  # noqa: E402

RESULTS_DIR = Path(__file__).resolve().parent / "results"
#: BOOM_STATUS frames handed to the receiver before timing: enough for its trust to return
HEARD_FRAMES = 10


class StillClock:
    """A Clock that moves only when told: the controller never times out mid-benchmark."""

    def __init__(self) -> None:
        self.monotonic_s = 1000.0

    def monotonic(self) -> float:
        return self.monotonic_s

    def time(self) -> float:
        return 1.7e9 + self.monotonic_s


def transmit_checked_per_record(link: BoomLink, plan: CurrentPlan) -> None:
    """The link's transmit as before ef4a13c: whether `plan` is still the current plan,
    once per target record, and no admission check between pages (the baseline)."""
    for record in plan.records:
        with link._lock:
            if link._plans.plan is not plan:
                return
            pages = encode_target_pages(record, link._target_counter)
        for payload in pages:
            if not link._send(link._target_id, payload):
                return
            with link._lock:
                link._target_counter += 1
                link._frames_sent[TARGET] += 1


def heard_link(targets: int) -> tuple[BoomLink, StillClock, CurrentPlan]:
    """A link on a private virtual channel (its threads not started: only the calls
    timed run), its controller heard parked and trusted, a plan of `targets` offered."""
    data = merge_tables(load_config().model_dump(),
                        {"can": {"interface": "virtual",
                                 "channel": f"bench-{uuid.uuid4().hex}"}})
    config = Config.model_validate(data)
    clock = StillClock()
    link = BoomLink(config, ["left", "right"], clock=clock)
    link._bus.open()
    link.set_status(ServiceState.OK, {"left": True, "right": True}, False)
    boom_id = codec.frame_id(codec.BOOM, config.can.controller_address)
    for counter in range(HEARD_FRAMES):
        payload = codec.encode_boom_status(
            codec.BoomStatus(codec.BoomState.PARKED, False, 0, None), counter % 15)
        link.handle_frame(can.Message(arbitration_id=boom_id, data=payload,
                                      is_extended_id=True))
        clock.monotonic_s += 0.1
    clock.monotonic_s += 0.01
    plan = Plan(frame_set_id=1, timestamp_s=clock.monotonic(), rocks=[], oversize=[],
                targets=[Target(rock_id=index, break_point_m=np.array([0.1 * index, 0.0, 0.3]),
                                normal=np.array([0.0, 0.0, 1.0]), difficulty=2.0, order=index)
                         for index in range(targets)])
    if link.offer_plan(plan) is None:
        refused = link.stats()["plans_refused"]
        raise SystemExit(f"bench_link_pages: the plan was refused ({refused})")
    current = link._plans.plan
    assert current is not None
    if not link._still_sendable(current):
        raise SystemExit("bench_link_pages: the offered plan is not admissible")
    return link, clock, current


def run(targets: int, repeats: int) -> dict:
    link, _, plan = heard_link(targets)
    variants = {"per_page_admission": link._transmit,
                "per_record_baseline": lambda current: transmit_checked_per_record(link,
                                                                                  current)}
    pages_per_plan = sum(len(encode_target_pages(record, 0)) for record in plan.records)
    seconds: dict[str, list[float]] = {name: [] for name in variants}
    sent_before = link.stats()["frames_sent"][TARGET]
    order = list(variants.items())
    for _ in range(repeats):
        order.reverse()  # ABBA: neither variant always runs first (caches, the scheduler)
        for name, transmit in order:
            begin = time.perf_counter()
            transmit(plan)
            seconds[name].append(time.perf_counter() - begin)
    sent = link.stats()["frames_sent"][TARGET] - sent_before
    if sent != 2 * repeats * pages_per_plan:
        raise SystemExit(f"bench_link_pages: {sent} pages sent, expected "
                         f"{2 * repeats * pages_per_plan}: a plan stopped early")
    checks = []
    for _ in range(repeats):
        begin = time.perf_counter()
        with link._lock:
            link._still_sendable(plan)
        checks.append(time.perf_counter() - begin)
    link.stop()
    medians_us = {name: float(np.median(values)) * 1e6 for name, values in seconds.items()}
    new, old = medians_us["per_page_admission"], medians_us["per_record_baseline"]
    return {
        "targets": targets, "pages_per_plan": pages_per_plan, "repeats": repeats,
        "median_us_per_plan": {name: round(value, 1) for name, value in medians_us.items()},
        "median_us_per_page": {name: round(value / pages_per_plan, 2)
                               for name, value in medians_us.items()},
        "added_us_per_page": round((new - old) / pages_per_plan, 2),
        "ratio_per_page_to_baseline": round(new / old, 3),
        "one_check_median_us": round(float(np.median(checks)) * 1e6, 2),
    }


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=16, choices=range(1, 17),
                        metavar="1-16", help="targets in the plan sent")
    parser.add_argument("--repeats", type=int, default=2000, help="plans sent per variant")
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    parser.add_argument("--results", type=Path, default=RESULTS_DIR,
                        help="write the run's figures as one new file in this directory")
    parser.add_argument("--no-results", action="store_true", help="no results file")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    begun = datetime.now(UTC)
    document = {"command": " ".join(["benchmarks/bench_link_pages.py",
                                     *(argv if argv is not None else sys.argv[1:])]),
                "commit": commit(), "started": begun.strftime("%Y-%m-%dT%H:%M:%SZ"),
                "machine": describe_machine(), **run(args.targets, args.repeats)}
    text = json.dumps(document, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    if not args.no_results:
        args.results.mkdir(parents=True, exist_ok=True)
        path = args.results / f"link-pages-{begun.strftime('%Y%m%dT%H%M%SZ')}.json"
        path.write_text(text + "\n")
        print(f"results: {path}", file=sys.stderr)


if __name__ == "__main__":
    main()
