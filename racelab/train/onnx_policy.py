"""The policy as ONNX: export of a TorchScript actor (policy.pt, observation normaliser included) to
policy.onnx, the parity check between the two, and an onnxruntime-backed policy for `evaluate`.

The contract is policy.pt's: input `obs` (batch × 36 float32, the policy observation), output `actions`
(batch × 4 float32, before clamping), any batch size.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import torch

INPUT, OUTPUT = "obs", "actions"
OPSET = 17
PARITY_SAMPLES = 1000
#: |onnx − torch| ≤ PARITY_TOL · max(1, |torch|): 1e-5 on the actions the environment applies ([-1, 1]), relative
#: for the raw outputs beyond (an output of 12 rounds at ~1e-6 in float32; 128-term sums reorder differently).
PARITY_TOL = 1e-5


class OnnxMismatch(RuntimeError):
    """The ONNX model's actions differ from the TorchScript actor's beyond the tolerance."""


def load_torchscript(path: str | Path) -> torch.jit.ScriptModule:
    """The TorchScript actor at `path`, on the CPU, in eval mode."""
    module = torch.jit.load(str(path), map_location="cpu")
    module.eval()
    return module


def observation_dim(module: torch.nn.Module) -> int:
    """The observation size the actor takes (its first layer's inputs)."""
    state = module.state_dict()
    if "mlp.0.weight" not in state:
        raise ValueError("the policy holds no MLP actor (no mlp.0.weight)")
    return int(state["mlp.0.weight"].shape[1])


def export_onnx(policy: str | Path, out: str | Path) -> Path:
    """Export the TorchScript actor `policy` (policy.pt) as ONNX to `out`, with a dynamic batch size.

    torch's TorchScript-based exporter (`dynamo=False`) takes the scripted module as it is; the dynamo
    exporter would need onnxscript and a traceable eager module.
    """
    import onnx

    module = load_torchscript(policy)
    dummy = torch.zeros(1, observation_dim(module))
    out = Path(out)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation notice and _decide_input_format
        torch.onnx.export(module, (dummy,), str(out), dynamo=False, input_names=[INPUT], output_names=[OUTPUT],
                          dynamic_axes={INPUT: {0: "batch"}, OUTPUT: {0: "batch"}}, opset_version=OPSET)
    onnx.checker.check_model(onnx.load(str(out)))
    return out


def parity_observations(module: torch.nn.Module, n: int = PARITY_SAMPLES, seed: int = 0) -> torch.Tensor:
    """`n` observations to compare the two models on: drawn around the observation normaliser's mean with
    its std (where the trained policy sees its inputs), else standard normal, plus a few of 3× the spread.
    """
    gen = torch.Generator().manual_seed(seed)
    dim = observation_dim(module)
    z = torch.randn(n, dim, generator=gen)
    z[: n // 10] *= 3.0
    state = module.state_dict()
    mean, std = state.get("obs_normalizer._mean"), state.get("obs_normalizer._std")
    if mean is not None and std is not None:
        return mean.reshape(1, dim) + std.reshape(1, dim) * z
    return z


class OnnxSession:
    """An onnxruntime session of a policy.onnx on the CPU: numpy observations → numpy actions."""

    def __init__(self, path: str | Path, threads: int = 1) -> None:
        import onnxruntime as ort

        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        self.path = Path(path)
        self.session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
        inputs = self.session.get_inputs()
        if len(inputs) != 1:
            raise ValueError(f"{path}: expected one input (the observation), found {len(inputs)}")
        self.input = inputs[0].name
        self.obs_dim = inputs[0].shape[-1] if isinstance(inputs[0].shape[-1], int) else None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions for a batch of observations."""
        return self.session.run(None, {self.input: np.ascontiguousarray(obs, dtype=np.float32)})[0]


def check_parity(policy: str | Path, onnx_path: str | Path, *, n: int = PARITY_SAMPLES, tol: float = PARITY_TOL,
                 seed: int = 0) -> dict:
    """Compare the ONNX model's actions with the TorchScript actor's on `n` observations; raises
    `OnnxMismatch` unless |onnx − torch| ≤ tol·max(1, |torch|) everywhere (so within tol on the clamped
    actions the environment applies). Returns the check's record.
    """
    module = load_torchscript(policy)
    obs = parity_observations(module, n, seed)
    with torch.inference_mode():
        expected = module(obs).numpy()
    got = OnnxSession(onnx_path)(obs.numpy())
    if got.shape != expected.shape:
        raise OnnxMismatch(f"{onnx_path}: actions of shape {got.shape}, the TorchScript actor gives {expected.shape}")
    a, b = got.astype(np.float64), expected.astype(np.float64)
    diff = np.abs(a - b)
    scaled = diff / np.maximum(1.0, np.abs(b))
    applied = np.abs(np.clip(a, -1.0, 1.0) - np.clip(b, -1.0, 1.0))
    record = {"observations": n, "seed": seed, "tolerance": tol, "max_abs_diff": float(diff.max()),
              "max_scaled_diff": float(scaled.max()), "max_abs_diff_applied": float(applied.max()),
              "max_abs_action": float(np.abs(b).max())}
    if not np.all(np.isfinite(a)) or not np.all(scaled <= tol):
        worst = int(np.nanargmax(scaled) // scaled.shape[1])
        raise OnnxMismatch(f"{onnx_path} differs from {Path(policy).name}: max |Δaction|/max(1, |action|) "
                           f"{record['max_scaled_diff']:.3g} > {tol:g} (worst at observation {worst} of {n})")
    return record


class OnnxPolicy:
    """`evaluate`'s policy from a policy.onnx: the environment's policy observation → actions, as a tensor on
    the environment's device (inference runs on the CPU).
    """

    def __init__(self, path: str | Path, device: torch.device | str = "cpu") -> None:
        self.session = OnnxSession(path)
        self.device = torch.device(device)

    def __call__(self, obs) -> torch.Tensor:
        """Actions for the environment's observation groups (the policy group)."""
        x = obs["policy"]
        actions = self.session(x.detach().to("cpu", torch.float32).numpy())
        return torch.from_numpy(actions).to(self.device)
