"""The fast inference path (`vla_jax.models.inference`) against the model it speeds up."""

import dataclasses

import jax
import numpy as np

from benchmarks import bench_infer, harness
from configs.arms import ARMS
from configs.sizes import SIZES
from experiments.registry import EXPERIMENTS
from vla_jax.data import transforms
from vla_jax.experiment.runner import Launch, plan
from vla_jax.models import inference, llama, vla
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.sizes import get_config

LORA_TINY = get_config("tiny", lora=LoRAConfig())  # the paper's adapters on the tiny model


def test_predict_equals_the_model_on_host_preprocessed_inputs():
    """The fast path (merged, cast once, uint8 normalised on device, decode fused) computes the same
    chunk as the unmerged float32 model on inputs normalised by hand."""
    config = LORA_TINY
    # Random values everywhere, adapters and FiLM included, so merging has something to fold in.
    params = harness.random_params(jax.eval_shape(lambda: vla.init(jax.random.key(3), config)), seed=4, scale=0.05)
    codec = bench_infer.synthetic_codec(config.action_dim)
    observation = bench_infer.synthetic_observation(config, num_images=2, prompt_length=4, seed=0)
    fast = np.asarray(inference.make_predict(config, codec)(inference.inference_params(params, config), observation))
    # The training transforms' host normalisation, for the reference.
    host = [transforms.SIGLIP_NORMALIZE(observation["images"]), transforms.DINO_NORMALIZE(observation["images"])]
    batch = {"pixels_siglip": host[0], "pixels_dino": host[1],
             "tokens": observation["tokens"], "token_mask": observation["token_mask"],
             "proprio": observation["proprio"], "proprio_pad": np.zeros((1, 2), bool)}
    outputs, _ = jax.jit(lambda p, b: vla.apply(p, b, config, train=False, hand_head=False))(params, batch)
    reference = np.asarray(codec.decode(outputs["actions"], observation["proprio"][:, -1]))
    assert fast.shape == (1, config.chunk, 23)
    np.testing.assert_allclose(fast, reference, rtol=1e-4, atol=1e-4)


def test_a_scanned_training_layout_predicts_what_the_unrolled_one_does():
    """A model trained with scanned, rematerialised LLM layers is served unrolled: the same chunk."""
    unrolled = LORA_TINY
    scanned = dataclasses.replace(unrolled, llm=dataclasses.replace(unrolled.llm, scan_layers=True,
                                                                       remat_policy="nothing_saveable"))
    params = harness.random_params(jax.eval_shape(lambda: vla.init(jax.random.key(3), unrolled)), seed=5, scale=0.05)
    stacked = {**params, "llm": llama.to_layer_layout(params["llm"], scan_layers=True)}
    assert "layers" in stacked["llm"] and "layers_0" not in stacked["llm"]
    codec = bench_infer.synthetic_codec(unrolled.action_dim)
    observation = bench_infer.synthetic_observation(unrolled, num_images=1, prompt_length=4, seed=1)
    reference = inference.make_predict(unrolled, codec)(inference.inference_params(params, unrolled), observation)
    served = inference.make_predict(scanned, codec)(inference.inference_params(stacked, scanned), observation)
    np.testing.assert_allclose(np.asarray(served), np.asarray(reference), rtol=1e-5, atol=1e-5)


def test_inference_config_unrolls_and_gives_the_vits_the_llms_attention():
    """The `paper` preset trains scanned, rematerialised layers with XLA's attention in the ViTs
    (cuDNN's backward rejects their 261 tokens); serving unrolls, drops remat, and runs every
    encoder on cuDNN's forward."""
    trained = plan(EXPERIMENTS.get("paper"), ARMS, SIZES, Launch())[0][1].model
    assert trained.llm.scan_layers and trained.siglip.attention == trained.dino.attention == "xla"
    served = inference.inference_config(trained)
    assert not served.llm.scan_layers and served.llm.remat_policy is None
    assert served.llm.attention == served.siglip.attention == served.dino.attention == "cudnn"
    assert dataclasses.replace(served, llm=trained.llm, siglip=trained.siglip, dino=trained.dino) == trained
