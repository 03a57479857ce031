"""The Python half of vla-rl's collectives (crates/dist): torch.distributed's c10d on buffers
that Rust owns.

The Rust side (crates/dist/src/group.rs) embeds this file and calls these functions with a
contiguous buffer's address, element count and dtype; each is viewed in place as a torch.Tensor
(CPU: a ctypes array handed to torch.frombuffer; CUDA: an object exposing
__cuda_array_interface__), so no byte is copied between tch and torch, and no build of tch's
`python-extension` is needed. The embedded interpreter imports the same libtorch the binary
links, so both sides share one allocator and one set of CUDA streams. Every call is
synchronous on the CPU side (NCCL: enqueued on the current stream, which tch uses too), so the
Rust buffer outlives the collective that reads and writes it.
"""

import ctypes
import datetime
import os

import torch
import torch.distributed as dist

_DTYPES = {
    "float32": torch.float32,
    "float64": torch.float64,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
    "int64": torch.int64,
    "int32": torch.int32,
    "int16": torch.int16,
    "int8": torch.int8,
    "uint8": torch.uint8,
    "bool": torch.bool,
}

_OPS = {
    "sum": dist.ReduceOp.SUM,
    "min": dist.ReduceOp.MIN,
    "max": dist.ReduceOp.MAX,
}

# The device small host-side values (statistics) travel on: CPU for Gloo, the rank's GPU for NCCL.
_device = torch.device("cpu")
# A Gloo group with the long stage timeout, for waiting while rank 0 works alone.
_stages = None


def _store(rank, world, timeout):
    """What init_method="env://" connects to, with every key under the torchrun attempt.

    torchrun's agent serves the store (TORCHELASTIC_USE_AGENT_STORE) and keeps it across
    `--max-restarts` restarts, and torch.distributed's keys carry no attempt: a restarted rank
    can read a killed rank's Gloo address (or NCCL id) of the attempt before and fail with
    "Connection refused" (pytorch/pytorch#135712). TORCHELASTIC_RESTART_COUNT, which torchrun
    gives every worker of an attempt alike, separates them.
    """
    agent = os.environ.get("TORCHELASTIC_USE_AGENT_STORE") == "True"
    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), world,
                          is_master=not agent and rank == 0, timeout=timeout,
                          multi_tenant=not agent)
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
    return dist.PrefixStore(f"vla-rl/attempt-{attempt}", store)


def init(backend, timeout_s, stage_timeout_s, env, device_index):
    """Joins the process group. `env`: RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT as the Rust
    side resolved them (torchrun's, or Slurm's mapped)."""
    global _device, _stages
    os.environ.update(env)
    if backend == "nccl":
        torch.cuda.set_device(device_index)
        _device = torch.device("cuda", device_index)
    timeout = datetime.timedelta(seconds=timeout_s)
    rank, world = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    dist.init_process_group(backend=backend, store=_store(rank, world, timeout), rank=rank,
                            world_size=world, timeout=timeout)
    _stages = dist.new_group(backend="gloo", timeout=datetime.timedelta(seconds=stage_timeout_s))
    return dist.get_rank(), dist.get_world_size()


class _CudaBuffer:
    """A device buffer as __cuda_array_interface__ (version 2: no stream, no synchronisation)."""

    def __init__(self, ptr, nbytes):
        self.__cuda_array_interface__ = {
            "shape": (nbytes,),
            "typestr": "|u1",
            "data": (ptr, False),
            "version": 2,
        }


def view(ptr, numel, dtype, device_index):
    """The tensor of `numel` elements of `dtype` at address `ptr` (on GPU `device_index`, or the
    CPU when it is negative), sharing the memory: nothing is copied."""
    dt = _DTYPES[dtype]
    nbytes = numel * torch.empty((), dtype=dt).element_size()
    if device_index < 0:
        raw = (ctypes.c_uint8 * nbytes).from_address(ptr)
        return torch.frombuffer(raw, dtype=torch.uint8).view(dt)
    raw = torch.as_tensor(_CudaBuffer(ptr, nbytes), device=torch.device("cuda", device_index))
    return raw.view(dt)


def all_reduce(ptr, numel, dtype, device_index, op):
    dist.all_reduce(view(ptr, numel, dtype, device_index), op=_OPS[op])


def broadcast(ptr, numel, dtype, device_index, src):
    dist.broadcast(view(ptr, numel, dtype, device_index), src=src)


def all_reduce_values(values, op):
    """A small list of floats reduced over the ranks (statistics, counts): returns the result."""
    t = torch.tensor(values, dtype=torch.float64, device=_device)
    dist.all_reduce(t, op=_OPS[op])
    return t.tolist()


def all_gather_bytes(data):
    """Every rank's `data` (bytes), in rank order."""
    out = [None] * dist.get_world_size()
    dist.all_gather_object(out, bytes(data))
    return out


def barrier():
    if dist.get_backend() == "nccl":
        dist.barrier(device_ids=[_device.index])
    else:
        dist.barrier()


def wait_for_stage():
    """A barrier with the stage timeout."""
    dist.barrier(group=_stages)


def destroy():
    if dist.is_initialized():
        dist.destroy_process_group()
