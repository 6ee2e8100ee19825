"""Each benchmark runs at the `tiny` size on the CPU for a few iterations, so none can rot; the
numbers they write are checked for the relations that must hold whatever the machine."""

import gzip
import json
import re

import jax
import numpy as np
import pytest

from benchmarks import bench_infer, bench_levers, bench_peer_torch, bench_train, harness, trace_summary
from vla_jax.inference import predict as inference
from vla_jax.models import flops, vla
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.sizes import get_config

LORA_TINY = get_config("tiny", lora=LoRAConfig())  # the paper's adapters on the tiny model


def test_time_calls_reports_the_median_of_synchronised_calls():
    ticks = iter(range(100))
    synced = []
    timing = harness.time_calls(lambda: next(ticks), synced.append, warmup=2, iters=5)
    assert synced == list(range(7))  # every call, warm-up included, was waited for
    assert timing["iters"] == 5 and len(timing["samples_s"]) == 5
    assert timing["p10_s"] <= timing["median_s"] <= timing["p90_s"]


def test_random_params_have_the_shapes_and_dtypes_asked_for_and_are_not_zero():
    abstract = {"a": jax.ShapeDtypeStruct((3, 4), np.float32), "b": {"c": jax.ShapeDtypeStruct((5,), np.float32)}}
    params = harness.random_params(abstract, seed=1, dtype="bfloat16")
    assert params["a"].shape == (3, 4) and params["b"]["c"].dtype == np.dtype("bfloat16")
    assert np.all(np.asarray(params["a"], np.float32) != 0)


def test_bench_infer_tiny(tmp_path):
    out = tmp_path / "infer.json"
    bench_infer.main(["--size", "tiny", "--images", "2", "1", "--warmup", "1", "--iters", "2", "--out", str(out),
                      "--variant", "exact=xla_cpu_enable_fast_math:false", "--variant-images", "1"])
    record = json.loads(out.read_text())
    two, row, variant = record["results"]  # the variant at 1 image only
    assert two["images"] == 2 and row["images"] == variant["images"] == 1
    assert variant["variant"] == "exact" and variant["compiler_options"] == {"xla_cpu_enable_fast_math": False}
    assert variant["output_shape"] == row["output_shape"] and variant["flops"] == row["flops"]
    # The variant's chunks of two alternated observations against the base program's: the same model.
    assert "chunks" not in row and 0 <= variant["max_rel_diff_from_base"] < 1e-2
    assert row["output_shape"] == [1, 4, 23] and row["output_finite"]
    assert row["flops"] == flops.count_flops(inference.inference_config(get_config("tiny")), batch_size=1, num_images=1, prompt_length=32,
                                             lora=False, hand_head=False).forward
    assert row["ratio_to_floor"] == pytest.approx(row["predict"]["median_s"] / row["floor_s"])
    # The per-stage split names the VLA's modules (as trace_summary --hlo does) and adds up.
    assert set(row["flops_by_stage"]) == {"siglip", "dino", "projector", "proprio_projector", "llm", "action_head"}
    assert sum(row["flops_by_stage"].values()) == row["flops"]
    assert record["matmul_tflops"] > 0
    # The host split: the repeated prompt skips the condition program; the other two dispatch.
    for parts in row["host_split"].values():
        assert parts["condition_dispatch_s"] == 0.0
        assert parts["encode_dispatch_s"] > 0 and parts["decode_dispatch_s"] > 0 and parts["wait_s"] >= 0
        assert parts["call_returns_s"] >= max(parts["encode_dispatch_s"], parts["decode_dispatch_s"])


def test_agreement_measures_the_largest_difference_against_the_base_magnitude():
    base = np.array([[1.0, -4.0], [2.0, 0.5]])
    assert bench_infer.agreement(base + np.array([[0.0, 0.0], [-1.0, 0.0]]), base) == {
        "max_abs_diff_from_base": 1.0, "max_rel_diff_from_base": 0.25}


def test_parse_variant_types_values_and_rejects_malformed_specs():
    assert bench_infer.parse_variant("a=x:true,y:false,z:3,w:fast") == ("a", {"x": True, "y": False, "z": 3, "w": "fast"})
    for bad in ("a", "=x:1", "a=x"):
        with pytest.raises(ValueError, match="--variant"):
            bench_infer.parse_variant(bad)


def test_bench_levers_tiny(tmp_path):
    out = tmp_path / "levers.json"
    bench_levers.main(["--iters", "2", "--depth", "3", "--argument-counts", "1", "8", "--out", str(out)])
    record = json.loads(out.read_text())
    attention = record["attention"]["variants"]
    # The split computes the VLA mask: the same keys per query, only the masked ones left out.
    assert attention["split"]["max_abs_diff_to_vla_mask"] < 1e-2  # bf16 outputs
    assert all(row["per_call_us"] > 0 for row in attention.values())
    # The Pallas kernel (through the interpreter on the CPU) computes the VLA mask too.
    (kernel,) = [row for name, row in attention.items() if name.startswith("pallas_")]
    assert kernel["max_abs_diff_to_vla_mask"] < 1e-2
    assert set(record["arguments"]["us_per_call"]) == {"1", "8"}
    assert all(row["max_abs_diff_to_separate"] == 0.0 for row in record["stacked"]["variants"].values())
    # The paired serving encoders compute the two ViTs' features (tests/test_paired_vits.py checks
    # the pairing itself): float32 at `tiny` on the CPU.
    paired = record["paired_vits"]["variants"]["paired"]
    for tower in ("siglip", "dino"):
        assert paired[f"{tower}_max_abs_diff"] <= 1e-4 * paired[f"{tower}_max_abs"]


def test_bench_train_tiny(tmp_path):
    out = tmp_path / "train.json"
    # Two steps per device on the suite's fake CPU devices; the scanned, rematerialised layout.
    bench_train.main(["--size", "tiny", "--images", "2", "--batch-size", "1", "--warmup", "1", "--iters", "2",
                      "--scan-layers", "--remat-policy", "nothing_saveable", "--lora-rank", "32",
                      "--loop-steps", "4", "--loop-pool", "2", "--out", str(out)])
    record = json.loads(out.read_text())
    (row,) = record["results"]
    assert row["batch"] == jax.device_count() and row["loss_finite"]
    assert row["samples_per_s"] == pytest.approx(row["batch"] / row["median_s"])
    assert 0 < row["mfu"]
    loop = record["trainer_loop"]
    assert len(loop["losses"]) == 4 and np.isfinite(loop["losses"]).all()
    assert loop["step_s"] > 0 and loop["samples_per_s"] == pytest.approx(loop["batch"] / loop["step_s"])
    assert record["trainable_params"] + record["frozen_params"] == sum(
        x.size for x in jax.tree.leaves(jax.eval_shape(lambda: vla.init(jax.random.key(0), LORA_TINY))))


def test_bench_peer_torch_tiny(tmp_path):
    out = tmp_path / "peer.json"
    bench_peer_torch.main(["--size", "tiny", "--images", "1", "--train-images", "2", "--warmup", "1",
                           "--iters", "2", "--train-iters", "2", "--lora-rank", "32", "--out", str(out)])
    record = json.loads(out.read_text())
    assert record["inference"][0]["median_s"] > 0
    (train,) = record["training"]
    assert train["samples_per_s"] > 0
    # The peer trains what ours trains, less the hand head (OFT has none) and the FiLM of each ViT's
    # last block, which the peer never builds because that block's output is not used.
    config = LORA_TINY
    abstract = jax.eval_shape(lambda: vla.init(jax.random.key(0), config))
    from flax import traverse_util
    from vla_jax.models.trainable import trainable_mask
    mask = traverse_util.flatten_dict(trainable_mask(abstract))
    leaves = traverse_util.flatten_dict(abstract)
    ours = sum(leaves[k].size for k in leaves if mask[k] and k[0] != "hand_head"
               and not ("film" in k and k[1] == f"blocks_{getattr(config, k[0]).depth - 1}"))
    assert train["trainable_params"] == ours


def test_trace_summary_splits_calls_at_idle_gaps_and_sums_kernel_time(tmp_path, capsys):
    def kernel(name, ts, dur):
        return {"ph": "X", "pid": 1, "tid": 7, "name": name, "ts": ts, "dur": dur}
    events = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
              {"ph": "M", "pid": 2, "name": "process_name", "args": {"name": "/host:CPU"}},
              {"ph": "X", "pid": 2, "tid": 1, "name": "host work", "ts": 0, "dur": 99999}]
    for start in (0, 10_000):  # two calls of [gemm 100 us, 50 us idle, 2 fusions 10 + 20 us], 9.8 ms apart
        events += [kernel("nvjet_sm90_x", start, 100), kernel("loop_add_fusion_3", start + 150, 10),
                   kernel("loop_add_fusion_17", start + 160, 20)]
    path = tmp_path / "t.trace.json.gz"
    with gzip.open(path, "wt") as handle:
        json.dump({"traceEvents": events}, handle)
    calls = trace_summary.split_calls(trace_summary.gpu_kernels(json.load(gzip.open(path))), gap_us=1500)
    assert [len(c) for c in calls] == [3, 3]
    trace_summary.main([str(path)])
    out = capsys.readouterr().out
    assert "span 0.18 ms  busy 0.13 ms  idle 0.05 ms" in out
    assert "matrix products" in out and "0.10 ms" in out and "0.03 ms" in out
    # The two copies of one fusion add up under their family: 30 us, two kernels a call.
    family = out.split("by family:")[1]
    assert re.search(r"loop_add_fusion\s+0\.030 ms  x2", family), family


def test_trace_summary_charges_idle_and_memsets_to_the_kernel_they_precede(tmp_path, capsys):
    def kernel(name, ts, dur):
        return {"ph": "X", "pid": 1, "tid": 7, "name": name, "ts": ts, "dur": dur}
    # fusion 0-5, 1 us idle, memset 6-7, 3 us idle, gemm 10-100; attention right after; 4 us idle,
    # the next layer's fusion (another numeric suffix, the same family).
    call = [kernel("fusion_713", 0, 5), kernel("Memset 0", 6, 1), kernel("nvjet_sm90_a", 10, 90),
            kernel("vla_attention", 100, 40), kernel("fusion_712", 144, 6)]
    idle, waits = trace_summary.idle_before(call)
    assert idle == {"nvjet_sm90_a": 5.0, "fusion": 4.0} and waits == {"nvjet_sm90_a": 1, "fusion": 1}
    events = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}}] + call
    path = tmp_path / "t.trace.json.gz"
    with gzip.open(path, "wt") as handle:
        json.dump({"traceEvents": events}, handle)
    trace_summary.main([str(path)])
    idle_table = capsys.readouterr().out.split("idle (and memsets) before each kernel family:")[1]
    assert re.search(r"nvjet_sm90_a\s+0\.005 ms  x1  \(5\.00 us each\)", idle_table), idle_table


def test_trace_summary_starts_a_call_where_its_first_program_starts_again():
    """Serving's encode and decode programs run back to back; one call's encoder can follow the
    previous call's decoder closer than the idle gap, and still begins a new call."""
    def kernel(module, ts):
        return {"ph": "X", "pid": 1, "name": "k", "ts": ts, "dur": 10, "args": {"hlo_module": module}}
    # 10 us apart, well under the gap
    kernels = [kernel(m, 20 * i) for i, m in enumerate(["enc", "enc", "dec", "dec", "enc", "dec", "dec"])]
    calls = trace_summary.split_calls(kernels, gap_us=1500)
    assert [[k["args"]["hlo_module"] for k in call] for call in calls] == [
        ["enc", "enc", "dec", "dec"], ["enc", "dec", "dec"]]
    # One program only: idle gaps alone split it.
    single = [dict(k, args={"hlo_module": "p"}) for k in kernels]
    assert [len(c) for c in trace_summary.split_calls(single, gap_us=1500)] == [7]
    assert [len(c) for c in trace_summary.split_calls(single, gap_us=5)] == [1] * 7


def test_trace_summary_attributes_kernels_to_model_stages_through_the_hlo(tmp_path, capsys):
    hlo = "\n".join([
        'ENTRY %main (p: bf16[2]) -> bf16[2] {',
        '  %loop_add_fusion.3 = bf16[2]{0} fusion(%p), kind=kLoop, calls=%f3, metadata={op_name="jit(predict)/VLA/dino/blocks_0/add" scheduling_name="a"}',
        '  %loop_add_fusion.17 = bf16[2]{0} fusion(%p), kind=kLoop, calls=%f17, metadata={op_name="jit(predict)/VLA/llm.embed/add"}',
        # Two instructions of two stages sharing one kernel: it cannot name a stage itself.
        '  %input_reduce_fusion.2 = f32[2]{0} fusion(%p), kind=kInput, calls=%r2, metadata={op_name="jit(predict)/VLA/dino/blocks_0/norm1/reduce_sum" deduplicated_name="input_reduce_fusion.2"}',
        '  %input_reduce_fusion.5 = f32[2]{0} fusion(%p), kind=kInput, calls=%r5, metadata={op_name="jit(predict)/VLA/llm/layers_0/norm/reduce_sum" deduplicated_name="input_reduce_fusion.2"}',
        '  %concatenate_fusion.1 = bf16[4]{0} fusion(%p), kind=kLoop, calls=%c1, metadata={op_name="jit(predict)/VLA/concatenate"}',
        '  ROOT %convert.1 = f32[2]{0} convert(%p), metadata={op_name="jit(predict)/convert_element_type"}',
        '}'])
    stages = trace_summary.kernel_stages(hlo)
    assert stages == {(None, "loop_add_fusion_3"): "dino", (None, "loop_add_fusion_17"): "llm",
                      (None, "input_reduce_fusion_2"): None, (None, "concatenate_fusion_1"): "VLA glue",
                      (None, "convert_1"): "outside the VLA"}
    # Serving's programs: the VLA's stage methods, the condition program's FiLM; one kernel name in
    # two modules is looked up in the module a trace event names.
    assert trace_summary.stage_of("jit(predict_encode)/VLA.encode/siglip/blocks_3/fc1/dot_general") == "siglip"
    assert trace_summary.stage_of("jit(predict_decode)/VLA.decode/concatenate") == "VLA glue"
    assert trace_summary.stage_of("jit(predict_condition)/FusedFiLM/dot_general") == "film"
    assert trace_summary.stage_of("jit(predict_encode)/paired_vits/ViT/patch_embed/dot_general") == "vits"
    def line(op_name):
        return f'  %fusion.4 = bf16[2]{{0}} fusion(%p), kind=kLoop, calls=%f, metadata={{op_name="{op_name}"}}'
    two = {**trace_summary.kernel_stages("HloModule jit_a, x=1\n" + line("jit(a)/VLA.encode/dino/add")),
           **trace_summary.kernel_stages("HloModule jit_b\n" + line("jit(b)/VLA.decode/llm/add"))}
    assert two == {("jit_a", "fusion_4"): "dino", ("jit_b", "fusion_4"): "llm"}
    events = [{"name": "fusion_4", "ts": 0, "dur": 1, "args": {"hlo_module": "jit_b"}},
              {"name": "fusion_4", "ts": 1, "dur": 2, "args": {"hlo_module": "jit_a"}}]
    assert list(trace_summary.stage_times(events, two)) == ["llm", "dino"]

    def kernel(name, ts, dur):
        return {"ph": "X", "pid": 1, "tid": 7, "name": name, "ts": ts, "dur": dur}
    # dino fusion 10 us; a cuBLAS kernel after 5 us idle (dino's); the llm fusion after 5 us idle;
    # the shared reduction right after it (the llm's, from the kernel before it).
    call = [kernel("loop_add_fusion_3", 0, 10), kernel("nvjet_sm90_x", 15, 100),
            kernel("loop_add_fusion_17", 120, 20), kernel("input_reduce_fusion_2", 140, 10)]
    assert trace_summary.stage_times(call, stages) == {
        "dino": {"busy_us": 110.0, "span_us": 115.0, "kernels": 2},
        "llm": {"busy_us": 30.0, "span_us": 35.0, "kernels": 2}}

    meta = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}}]
    trace = tmp_path / "t.trace.json.gz"
    with gzip.open(trace, "wt") as handle:
        json.dump({"traceEvents": meta + call + [dict(e, ts=e["ts"] + 10_000) for e in call]}, handle)
    (tmp_path / "hlo.txt").write_text(hlo)
    # 1e10 FLOPs at 100 TFLOP/s: a 100 us floor for dino; 7e9: 70 us for the llm.
    infer = {"matmul_tflops": 100.0, "profile_images": 2,
             "results": [{"images": 1, "flops_by_stage": {"dino": 1}},
                         {"images": 2, "flops_by_stage": {"dino": 1e10, "llm": 7e9}}]}
    (tmp_path / "infer.json").write_text(json.dumps(infer))
    trace_summary.main([str(trace), "--hlo", str(tmp_path / "hlo.txt"), "--infer-json", str(tmp_path / "infer.json")])
    out = capsys.readouterr().out.split("by model stage")[1]
    assert "2 images, floors at 100 TFLOP/s" in out
    assert re.search(r"dino\s+2 kernels  busy   0\.11 ms  span   0\.12 ms  floor   0\.10 ms  span/floor  1\.15", out), out
    assert re.search(r"llm\s+2 kernels  busy   0\.03 ms  span   0\.04 ms  floor   0\.07 ms  span/floor  0\.50", out), out
    # Bad input: floors without the HLO that finds the stages; a file that is not optimised HLO text.
    with pytest.raises(SystemExit):
        trace_summary.main([str(trace), "--infer-json", str(tmp_path / "infer.json")])
    (tmp_path / "not_hlo.txt").write_text("hello\n")
    with pytest.raises(ValueError, match="not_hlo.txt has no HLO instruction"):
        trace_summary.main([str(trace), "--hlo", str(tmp_path / "not_hlo.txt")])
