"""``tweezers campaign``: run a campaign of virtual sessions on Dask, and plot its maps.

``tweezers campaign run SPEC --out DIR [--scheduler ADDR]`` validates the campaign file
(JSON or TOML, the body of ``POST /api/campaigns``), runs its cells on a local Dask cluster
(or the scheduler at ``ADDR``, also ``TWEEZERS_DASK_SCHEDULER``) with a progress bar, and
writes ``DIR/campaign.sqlite3`` (the cells, as they finish), ``DIR/campaign.zarr`` and
``DIR/campaign.nc`` (the dataset), then prints a summary. Run the same command again after
an interruption (Ctrl-C, a lost cluster): the finished cells are kept, the rest runs.

``tweezers campaign plot DIR --x sample.k --y sample.c --quantity rel_error`` draws a
heatmap of one figure of merit (``rel_error``, ``std_over_crb``, ``coverage``, ``std_z``,
``bias``) of k or c over two axes of a grid campaign as a PNG.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

__all__ = ["register", "run_command", "plot_command", "load_spec"]

DATABASE = "campaign.sqlite3"
ZARR = "campaign.zarr"
NETCDF = "campaign.nc"


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "campaign", help="run a campaign of virtual sessions on Dask, plot its maps",
        description="Campaigns of virtual experiments: a grid or Latin hypercube of simulated "
        "sessions run on a Dask cluster, gathered into one xarray dataset (docs/campaigns.md).")
    sub = p.add_subparsers(dest="campaign_command", required=True, metavar="ACTION")
    r = sub.add_parser("run", help="run (or resume) a campaign file into DIR")
    r.add_argument("spec", help="campaign file, JSON or TOML (the body of POST /api/campaigns)")
    r.add_argument("--out", required=True, help="folder of the results (created)")
    r.add_argument("--scheduler", default=os.environ.get("TWEEZERS_DASK_SCHEDULER"),
                   help="Dask scheduler address (tcp://host:8786); default: a local cluster")
    r.add_argument("--workers", type=int, default=None,
                   help="workers of the local cluster (default: the cores)")
    r.add_argument("--max-cells", type=int, default=10_000,
                   help="most cells the campaign may have (default 10000)")
    r.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to reach the scheduler (default 10)")
    r.set_defaults(func=run_command)
    q = sub.add_parser("plot", help="heatmap of a figure of merit over two axes, as PNG")
    q.add_argument("folder", help="the --out folder of a campaign run")
    q.add_argument("--x", required=True, help="axis path on x (e.g. sample.k)")
    q.add_argument("--y", required=True, help="axis path on y (e.g. sample.c)")
    q.add_argument("--quantity", default="rel_error",
                   choices=["rel_error", "std_over_crb", "coverage", "std_z", "bias"])
    q.add_argument("--parameter", default="c", choices=["k", "c"],
                   help="the estimate mapped (default c)")
    q.add_argument("--output", default=None,
                   help="PNG file (default FOLDER/map-<parameter>-<quantity>.png)")
    q.set_defaults(func=plot_command)


def _messages(errors) -> str:
    return "; ".join(".".join(str(p) for p in e["loc"]) + ": " + e["msg"] for e in errors)


def load_spec(path: str):
    """The :class:`~server.campaigns.spec.CampaignCreate` in a JSON or TOML file.

    Raises
    ------
    ValueError
        Unreadable file, or a field that is wrong (named).
    """
    from pydantic import ValidationError

    from server.campaigns.spec import CampaignCreate

    try:
        text = Path(path).read_text()
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror}") from None
    try:
        if path.endswith(".toml"):
            import tomllib

            data = tomllib.loads(text)
        else:
            data = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"{path}: not valid {'TOML' if path.endswith('.toml') else 'JSON'}: "
                         f"{exc}") from None
    try:
        return CampaignCreate.model_validate(data)
    except ValidationError as exc:
        raise ValueError(f"{path}: {_messages(exc.errors())}") from None


def _open_campaign(folder: Path, request, args):
    """The campaign of ``folder``: the one stored there (resumed), or a new one."""
    from instrument.config import ConfigError
    from server.campaigns.runner import store_plan
    from server.campaigns.spec import plan_campaign
    from server.campaigns.storage import CampaignStore
    from server.spec import SessionLimits
    from server.store import Store

    wanted = request.model_dump(mode="json")
    store = Store(folder / DATABASE)
    campaigns = CampaignStore(store)
    rows, _ = campaigns.list(limit=1)
    if rows:
        row = rows[0]
        if row["request"] != wanted:
            store.close()
            raise ValueError(f"{folder} holds another campaign ({row['name'] or row['id']}): "
                             "choose another --out")
        return store, campaigns, row
    try:
        plan = plan_campaign(request, limits=SessionLimits(), max_cells=args.max_cells)
    except ConfigError as exc:
        store.close()
        raise ValueError(f"{'.'.join(map(str, exc.loc))}: {exc.msg}") from None
    row = store_plan(campaigns, "campaign", plan, scheduler=args.scheduler or "local")
    return store, campaigns, row


def run_command(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from instrument.campaigns.dataset import to_netcdf, write_zarr
    from instrument.campaigns.run import ClusterUnavailable, connect, dashboard_link, disconnect
    from server.campaigns.cell import warm_worker
    from server.campaigns.runner import RunControl, campaign_dataset, run_stored

    err = Console(stderr=True)
    request = load_spec(args.spec)
    folder = Path(args.out)
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"--out: cannot create {folder}: {exc.strerror}") from None
    store, campaigns, row = _open_campaign(folder, request, args)
    campaign_id = row["id"]
    try:
        done_before = row["cells_done"]
        if row["status"] in ("completed", "aborted") and done_before == row["cells_total"]:
            err.print(f"{folder}: the campaign is complete ({row['cells_total']} cells)")
        else:
            if done_before:
                err.print(f"resuming: {done_before} of {row['cells_total']} cells are done")
            try:
                client = connect(args.scheduler, n_workers=args.workers, timeout=args.timeout,
                                 warm=warm_worker)
            except ClusterUnavailable as exc:
                raise ValueError(str(exc)) from None
            link = dashboard_link(client)
            err.print(f"Dask: {args.scheduler or 'local cluster'}, "
                      f"{len(client.scheduler_info()['workers'])} workers"
                      + (f", dashboard {link}" if link else ""))
            control = RunControl()
            start = time.perf_counter()
            columns = (TextColumn("cells"), BarColumn(), MofNCompleteColumn(),
                       TextColumn("{task.fields[failed]} failed"), TimeElapsedColumn(),
                       TimeRemainingColumn())
            try:
                with Progress(*columns, console=err) as bar:
                    task = bar.add_task("cells", total=row["cells_total"], completed=done_before,
                                        failed=row["cells_failed"])
                    failed = row["cells_failed"]

                    def on_cell(index, outcome):
                        nonlocal failed
                        failed += outcome["status"] == "failed"
                        bar.update(task, advance=1, failed=failed)

                    status = run_stored(campaigns, campaign_id, client, control=control,
                                        on_cell=on_cell)
            except KeyboardInterrupt:
                control.stop()
                err.print(f"interrupted: the finished cells are kept in {folder / DATABASE}; "
                          "run the same command to resume")
                return 130
            finally:
                disconnect(client)
            elapsed = time.perf_counter() - start
            ran = campaigns.get(campaign_id)["cells_done"] - done_before
            err.print(f"{status}: {ran} cells in {elapsed:.1f} s "
                      f"({60 * ran / elapsed if elapsed > 0 else 0:.1f} per minute)")
        row = campaigns.get(campaign_id)
        ds = campaign_dataset(row, campaigns.cells(campaign_id))
        write_zarr(ds, folder / ZARR)
        to_netcdf(ds, folder / NETCDF)
        print_summary(ds, row)
        print(f"dataset: {folder / ZARR}, {folder / NETCDF}")
        return 0 if row["status"] == "completed" else 1
    finally:
        store.close()


def print_summary(ds, row) -> None:
    """The campaign's figures of merit, over all its completed cells, on stdout."""
    from rich.console import Console
    from rich.table import Table

    from instrument.campaigns.dataset import summarize

    overall = summarize(ds, over=list(ds.dims))
    table = Table(title=f"campaign {row['name'] or row['id']}: {row['cells_done']} of "
                        f"{row['cells_total']} cells, {row['cells_failed']} failed")
    for column in ("", "bias", "rel. RMS error", "std(z)", "coverage 2σ", "std/CRB"):
        table.add_column(column, justify="right")
    for q, unit in (("k", "N/m"), ("c", "N s/m")):
        def fmt(name, spec=".3g", q=q):
            value = float(overall[f"{q}_{name}"])
            return "-" if value != value else format(value, spec)
        table.add_row(q, f"{fmt('bias')} {unit}", fmt("rel_error"), fmt("std_z", ".2f"),
                      fmt("coverage", ".1%"), fmt("std_over_crb", ".2f"))
    Console(file=sys.stdout).print(table)


def plot_command(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from instrument.campaigns.dataset import heatmap, read_zarr

    folder = Path(args.folder)
    if not (folder / ZARR).exists():
        raise ValueError(f"{folder}: no {ZARR} (run `tweezers campaign run SPEC --out "
                         f"{folder}` first)")
    ds = read_zarr(folder / ZARR)
    grid = heatmap(ds, args.x, args.y, args.quantity, args.parameter)
    x = np.asarray(ds[args.x].values, dtype=float)
    y = np.asarray(ds[args.y].values, dtype=float)
    fig, ax = plt.subplots(figsize=(6, 4.5), dpi=120)
    mesh = ax.pcolormesh(np.arange(len(x) + 1), np.arange(len(y) + 1), grid.values,
                         shading="flat", cmap="viridis")
    ax.set_xticks(np.arange(len(x)) + 0.5, [f"{v:.3g}" for v in x], rotation=45)
    ax.set_yticks(np.arange(len(y)) + 0.5, [f"{v:.3g}" for v in y])
    ax.set_xlabel(args.x)
    ax.set_ylabel(args.y)
    labels = {"rel_error": "relative RMS error", "std_over_crb": "reported std / CRB",
              "coverage": "coverage (|z| ≤ 2)", "std_z": "std(z)", "bias": "bias"}
    ax.set_title(f"{args.parameter}: {labels[args.quantity]}")
    fig.colorbar(mesh, ax=ax)
    fig.tight_layout()
    output = Path(args.output or folder / f"map-{args.parameter}-{args.quantity}.png")
    fig.savefig(output)
    plt.close(fig)
    print(output)
    return 0
