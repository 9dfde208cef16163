"""The `platform` command."""

from __future__ import annotations

import json

import typer

app = typer.Typer(
    name="platform",
    help="racelab: batched drone-racing simulation, training, search and reports.",
    no_args_is_help=True,
    add_completion=False,
)
bench_app = typer.Typer(help="Benchmarks (numbers for docs/PERFORMANCE.md).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("sim")
def bench_sim(
    device: str = typer.Option("cpu", help="cpu or cuda (cuda:N for a given GPU)."),
    envs: int = typer.Option(4096, min=1, help="Number of environments."),
    steps: int = typer.Option(200, min=1, help="Policy steps to time (10 physics substeps each)."),
    baseline_steps: int = typer.Option(
        None, min=0, help="Policy steps of the eager-torch baseline (default min(steps, 20); 0 skips it)."
    ),
    track: str = typer.Option("powerloop", help="Track name or YAML path."),
    threads: int = typer.Option(1, min=1, help="torch CPU threads (the baseline; Warp's CPU kernel uses one)."),
    cuda_graph: bool = typer.Option(True, help="Replay the step as a captured CUDA graph."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object instead of a table."),
) -> None:
    """Time the fused Warp step against a plain eager-torch step of the same model."""
    import torch

    from racelab.sim.bench import run_sim_benchmark

    if device.startswith("cuda") and not torch.cuda.is_available():
        raise typer.BadParameter("no CUDA device is visible to torch", param_hint="--device")
    if not (device == "cpu" or device.startswith("cuda")):
        raise typer.BadParameter(f"{device!r}: expected cpu, cuda or cuda:N", param_hint="--device")
    torch.set_num_threads(threads)
    result = run_sim_benchmark(
        device=device, num_envs=envs, steps=steps, baseline_steps=baseline_steps, track=track, cuda_graph=cuda_graph
    )
    if as_json:
        typer.echo(json.dumps(result.to_dict()))
        return
    r = result
    typer.echo(f"device          {r.device} ({r.device_name}), {r.num_envs} envs, commit {r.commit}")
    typer.echo(f"warp            {r.policy_steps_per_s:14.4g} policy steps/s {r.substeps_per_s:14.4g} substeps/s")
    if r.baseline_substeps_per_s is not None:
        typer.echo(
            f"eager torch     {r.baseline_policy_steps_per_s:14.4g} policy steps/s "
            f"{r.baseline_substeps_per_s:14.4g} substeps/s"
        )
        typer.echo(f"speed-up        {r.speedup:.1f}×")


def main() -> None:
    """Entry point for `python -m racelab.cli`."""
    app()


if __name__ == "__main__":
    main()
