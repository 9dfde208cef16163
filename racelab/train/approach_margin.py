"""How far on the approach side each gate pass was: the margin over the pass rule's threshold.

The pass rule (seed eq. 4) fires when the target gate's frame x goes from above 0.1 m to at most 0.1 m
inside the opening. A pass needs the drone on the approach side first; a policy that swings back through
a gate and barely gets beyond x = 0.1 m before turning into it passes with a margin of millimetres and
misses the pass (and flies the loop again) under a slightly different vehicle.

The margin of one pass is the peak of x over the run of consecutive policy steps, just before the pass,
on which the target was that gate and x > 0.1 m, minus 0.1 m:

    margin = max{ x(t') : s ≤ t' ≤ t−1 } − 0.1,   x(t') > 0.1 for all s ≤ t' ≤ t−1,

where t is the pass step and x(t') the gate-frame x the task kernel tests (`RacingEnv.prev_gate_x`
before step t'+1). Sampled at the policy rate, as the rule is: a peak between two samples does not count
for the rule and does not count here. An approach from afar starts above the threshold, so its margin is
its distance at the first sample (metres); a swing back through the gate is the small case.
"""

from __future__ import annotations

import torch


class ApproachMargins:
    """Per gate, the smallest approach-side margin of the passes it is told about.

    Call `observe` before every `env.step` with the kernel's target and x(t−1), then `record` after it
    with the passes to count.
    """

    def __init__(self, num_envs: int, num_gates: int, threshold: float, device: torch.device | str = "cpu") -> None:
        self.threshold = threshold
        self.num_gates = num_gates
        # Peak of x in the current run above the threshold per env; −inf outside such a run.
        self.peak = torch.full((num_envs,), -torch.inf, device=device)
        self.peak_target = torch.full((num_envs,), -1, dtype=torch.long, device=device)
        self.min_margin = torch.full((num_gates,), torch.inf, device=device)
        self.passes = torch.zeros(num_gates, dtype=torch.long, device=device)

    def observe(self, target: torch.Tensor, gate_x: torch.Tensor) -> None:
        """The state the next step's pass test starts from. Shapes: (num_envs,) each; `target` the gate
        index, `gate_x` x(t−1) in that gate's frame [m].
        """
        target = target.long()
        above = gate_x > self.threshold
        running = torch.where(target == self.peak_target, torch.maximum(self.peak, gate_x), gate_x)
        self.peak = torch.where(above, running, -torch.inf)
        self.peak_target = target

    def record(self, passed: torch.Tensor) -> None:
        """Count the passes of the step just taken (after `observe` with the state before it). Shape:
        (num_envs,) bool.
        """
        margin = torch.where(passed, self.peak - self.threshold, torch.inf)
        self.min_margin.scatter_reduce_(0, self.peak_target.clamp(min=0), margin, reduce="amin")
        self.passes.scatter_add_(0, self.peak_target.clamp(min=0), passed.long())

    def per_gate(self) -> list[float | None]:
        """The smallest margin per gate in flight order [m]; None for a gate never passed."""
        return [float(m) if n > 0 else None for m, n in zip(self.min_margin.tolist(), self.passes.tolist(),
                                                            strict=True)]
