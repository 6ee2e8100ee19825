"""The fast inference path (`vla_jax.inference.predict`) against the model it speeds up."""

import dataclasses

import jax
import numpy as np

from benchmarks import bench_infer, harness
from configs.arms import ARMS
from configs.sizes import SIZES
from experiments.registry import EXPERIMENTS
from vla_jax.data import transforms
from vla_jax.experiment.runner import Launch, plan
from vla_jax.inference import predict as inference
from vla_jax.models import llama, vla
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
    fast = np.asarray(inference.Predict(config, codec)(inference.inference_params(params, config), observation))
    # The training transforms' host normalisation, for the reference.
    host = [transforms.SIGLIP_NORMALIZE(observation["images"]), transforms.DINO_NORMALIZE(observation["images"])]
    batch = {"pixels_siglip": host[0], "pixels_dino": host[1],
             "tokens": observation["tokens"], "token_mask": observation["token_mask"],
             "proprio": observation["proprio"]}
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
    reference = inference.Predict(unrolled, codec)(inference.inference_params(params, unrolled), observation)
    served = inference.Predict(scanned, codec)(inference.inference_params(stacked, scanned), observation)
    np.testing.assert_allclose(np.asarray(served), np.asarray(reference), rtol=1e-5, atol=1e-5)


def test_inference_config_unrolls_and_serves_the_llm_on_the_kernel_and_the_vits_on_cudnn():
    """The `paper` preset trains scanned, rematerialised layers with XLA's attention in the ViTs
    (cuDNN's backward rejects their 261 tokens); serving unrolls, drops remat, and runs every
    encoder on cuDNN's forward and the LLM on the VLA-mask kernel."""
    trained = plan(EXPERIMENTS.get("paper"), ARMS, SIZES, Launch())[0][1].model
    assert trained.llm.scan_layers and trained.siglip.attention == trained.dino.attention == "xla"
    served = inference.inference_config(trained)
    assert not served.llm.scan_layers and served.llm.remat_policy is None
    assert served.siglip.attention == served.dino.attention == "cudnn" and served.llm.attention == "pallas"
    assert dataclasses.replace(served, llm=trained.llm, siglip=trained.siglip, dino=trained.dino) == trained


def test_the_prompts_modulations_are_computed_once_per_prompt_and_parameters():
    """The condition program runs again only for a new prompt or new parameters, and a cached
    prompt predicts what a fresh Predict does; compiled ahead of time, the same chunks."""
    config = LORA_TINY
    params = harness.random_params(jax.eval_shape(lambda: vla.init(jax.random.key(3), config)), seed=6, scale=0.05)
    codec = bench_infer.synthetic_codec(config.action_dim)
    served = inference.inference_params(params, config)
    assert tuple(served) == inference.STAGES
    first = bench_infer.synthetic_observation(config, num_images=2, prompt_length=4, seed=0)
    second = {**first, "tokens": bench_infer.synthetic_observation(config, 2, 4, seed=1)["tokens"]}
    predict = inference.Predict(config, codec)
    runs = []
    condition = predict.programs["condition"]
    predict.programs["condition"] = lambda *args: runs.append(1) or condition(*args)
    chunks = [np.asarray(predict(served, obs)) for obs in (first, first, second, first)]
    assert len(runs) == 3  # first, (cached), second, first again
    np.testing.assert_array_equal(chunks[0], chunks[1])
    np.testing.assert_array_equal(chunks[0], chunks[3])
    assert not np.allclose(chunks[0], chunks[2], atol=1e-4)  # FiLM reads the prompt
    np.testing.assert_allclose(chunks[2], np.asarray(inference.Predict(config, codec)(served, second)), rtol=1e-6, atol=1e-6)
    np.asarray(predict(served, second))
    refilled = {**first, "tokens": first["tokens"].copy()}
    np.asarray(predict(served, refilled))  # computed for these tokens
    refilled["tokens"][:] = second["tokens"]  # the caller's own array, refilled in place
    np.testing.assert_array_equal(np.asarray(predict(served, refilled)), chunks[2])
    assert len(runs) == 6
    other = inference.inference_params(jax.tree.map(lambda x: 1.1 * x, params), config)
    np.asarray(predict(other, second))
    assert len(runs) == 7  # new parameters, same prompt: computed again
    compiled = inference.Predict(config, codec).compile(served, first)
    np.testing.assert_allclose(np.asarray(compiled(served, second)), chunks[2], rtol=1e-6, atol=1e-6)


def test_a_model_without_film_serves_without_the_condition_program():
    config = dataclasses.replace(LORA_TINY, film=False)
    params = harness.random_params(jax.eval_shape(lambda: vla.init(jax.random.key(3), config)), seed=7, scale=0.05)
    codec = bench_infer.synthetic_codec(config.action_dim)
    served = inference.inference_params(params, config)
    assert tuple(served) == ("encode", "decode")
    observation = bench_infer.synthetic_observation(config, num_images=1, prompt_length=4, seed=2)
    batch = {"pixels_siglip": transforms.SIGLIP_NORMALIZE(observation["images"]),
             "pixels_dino": transforms.DINO_NORMALIZE(observation["images"]),
             "tokens": observation["tokens"], "token_mask": observation["token_mask"],
             "proprio": observation["proprio"]}
    outputs, _ = vla.apply(params, batch, config, train=False, hand_head=False)
    reference = codec.decode(outputs["actions"], observation["proprio"][:, -1])
    np.testing.assert_allclose(np.asarray(inference.Predict(config, codec)(served, observation)), np.asarray(reference),
                               rtol=1e-4, atol=1e-4)


def test_predict_on_the_vla_mask_kernel_equals_predict_on_xlas_attention():
    """An LLM trained on the kernel serves on it (through Pallas' interpreter on the CPU): the
    chunk XLA's attention gives, a padded prompt included."""
    config = LORA_TINY
    kernel = dataclasses.replace(config, llm=dataclasses.replace(config.llm, attention="pallas"))
    assert inference.inference_config(kernel).llm.attention == "pallas"
    params = harness.random_params(jax.eval_shape(lambda: vla.init(jax.random.key(3), config)), seed=8, scale=0.05)
    codec = bench_infer.synthetic_codec(config.action_dim)
    observation = bench_infer.synthetic_observation(config, num_images=2, prompt_length=5, seed=2)
    observation["token_mask"] = observation["token_mask"].copy()
    observation["token_mask"][:, -2:] = False
    chunks = [np.asarray(inference.Predict(c, codec)(inference.inference_params(params, c), observation))
              for c in (config, kernel)]
    np.testing.assert_allclose(chunks[1], chunks[0], rtol=1e-4, atol=1e-4)
