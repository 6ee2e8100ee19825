"""The PyTorch peer: our VLA's architecture built the way OpenVLA-OFT builds it, timed on the same shapes.

    python benchmarks/bench_peer_torch.py --size paper --out peer.json

OFT's pieces, with random bf16 weights (nothing is downloaded: timm's named architectures are
built with pretrained=False, the LLM from a transformers config):
- vision: timm `vit_large_patch14_reg4_dinov2` and `vit_so400m_patch14_siglip_224` at 224 px,
  features = patch tokens of the second-to-last block (OpenVLA's `get_intermediate_layers`),
  DINOv2 then SigLIP fused along channels; FiLM between attention and MLP of every block
  (OFT's `FiLMedVisionTransformerBlock`), from the mean prompt embedding;
- projector: OpenVLA's fused GELU MLP 2176 -> 8704 -> 4096 -> 4096; proprio projector 50 -> 4096 -> 4096 (our per-frame features, two frames);
- LLM: transformers `LlamaForCausalLM` (LLaMA-2-7B shape, vocab 32064) with SDPA attention, run
  on input embeddings [BOS, patches, proprio, prompt, K*A zero action embeddings] with OFT's 2-D
  padding mask (so SDPA takes its causal kernel); the decoder only: the LM head's logits, which
  OFT also computes, are skipped, which favours the peer;
- action head: OFT's L1 MLP-ResNet over each chunk step's A action-token states (width
  `head_hidden` of our config, so both models do the same arithmetic; OFT's own is 4096 wide).
Training wraps the model in peft LoRA r=32, alpha=16, no dropout, on every linear layer of the
`--lora-scope` ("all": vision, projector and LLM, as OFT's `all-linear`; "llm": the decoder only),
trains FiLM, the proprio projector and the action head in full, AdamW 3e-4, L1 loss, bf16 weights
with peft's float32 adapters, eager mode (as OFT trains). Inference uses merged LoRA, i.e. plain
weights. Sizes come from vla_jax's named configs, so `--size tiny` runs on a CPU in seconds.
"""

from __future__ import annotations

import argparse
import gc
import re

import torch
import torch.nn.functional as F
from torch import nn

from benchmarks.harness import environment, time_calls, write_json
from vla_jax.actions.proprio import PROPRIO_FEATURES
from vla_jax.models.flops import count_flops
from vla_jax.models.lora import LoRAConfig
from vla_jax.models.sizes import get_config
from vla_jax.models.vla import VLAConfig

TIMM_NAMES = {"dino": "vit_large_patch14_reg4_dinov2", "siglip": "vit_so400m_patch14_siglip_224"}


class FiLMBlock(nn.Module):
    """A timm ViT block with OFT's FiLM between its attention and MLP halves."""

    def __init__(self, block: nn.Module, condition_width: int, width: int):
        super().__init__()
        self.block = block
        self.gamma = nn.Linear(condition_width, width)
        self.beta = nn.Linear(condition_width, width)

    def forward(self, x, condition):
        b = self.block
        x = x + b.drop_path1(b.ls1(b.attn(b.norm1(x))))
        x = x * (1 + self.gamma(condition)[:, None]) + self.beta(condition)[:, None]
        return x + b.drop_path2(b.ls2(b.mlp(b.norm2(x))))


class Featurizer(nn.Module):
    """timm ViT -> patch tokens of block `feature_block` (prefix tokens dropped), FiLM-conditioned."""

    def __init__(self, kind: str, config, condition_width: int):
        super().__init__()
        import timm

        self.vit = timm.create_model(
            TIMM_NAMES[kind], pretrained=False, num_classes=0, img_size=config.image_size,
            patch_size=config.patch, embed_dim=config.width, depth=config.depth, num_heads=config.heads,
            mlp_ratio=config.mlp_dim / config.width)
        used = config.feature_block % config.depth + 1
        self.blocks = nn.ModuleList(FiLMBlock(self.vit.blocks[i], condition_width, config.width) for i in range(used))

    def forward(self, pixels, condition):
        x = self.vit.norm_pre(self.vit.patch_drop(self.vit._pos_embed(self.vit.patch_embed(pixels))))
        for block in self.blocks:
            x = block(x, condition)
        return x[:, self.vit.num_prefix_tokens:]


class MLPResNet(nn.Module):
    def __init__(self, width_in: int, hidden: int, width_out: int, blocks: int = 2):
        super().__init__()
        self.norm_in, self.fc_in = nn.LayerNorm(width_in), nn.Linear(width_in, hidden)
        self.blocks = nn.ModuleList(nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.ReLU())
                                    for _ in range(blocks))
        self.norm_out, self.fc_out = nn.LayerNorm(hidden), nn.Linear(hidden, width_out)

    def forward(self, x):
        x = F.relu(self.fc_in(self.norm_in(x)))
        for block in self.blocks:
            x = x + block(x)
        return self.fc_out(self.norm_out(x))


class PeerVLA(nn.Module):
    def __init__(self, config: VLAConfig):
        super().__init__()
        from transformers import LlamaConfig, LlamaForCausalLM

        self.config = config
        c = config.llm
        llama = LlamaConfig(vocab_size=c.vocab_size, hidden_size=c.width, intermediate_size=c.mlp_dim,
                            num_hidden_layers=c.depth, num_attention_heads=c.heads, num_key_value_heads=c.kv_heads,
                            rms_norm_eps=c.norm_eps, max_position_embeddings=4096, attn_implementation="sdpa")
        self.llm = LlamaForCausalLM(llama)
        self.dino = Featurizer("dino", config.dino, c.width)
        self.siglip = Featurizer("siglip", config.siglip, c.width)
        fused = config.dino.width + config.siglip.width
        self.projector = nn.Sequential(nn.Linear(fused, 4 * fused), nn.GELU(), nn.Linear(4 * fused, c.width),
                                       nn.GELU(), nn.Linear(c.width, c.width))
        self.proprio_projector = nn.Sequential(nn.Linear(config.proprio_history * PROPRIO_FEATURES, c.width), nn.GELU(),
                                               nn.Linear(c.width, c.width))
        self.action_head = MLPResNet(config.action_dim * c.width, config.head_hidden, config.action_dim)

    def forward(self, batch):
        cfg = self.config
        b, n = batch["pixels_dino"].shape[:2]
        embed = self.llm.get_input_embeddings()
        prompt = embed(batch["tokens"])
        mask = batch["token_mask"]
        condition = (prompt * mask[..., None]).sum(1) / mask.sum(1, keepdim=True).clamp(min=1)
        condition = condition.repeat_interleave(n, dim=0)
        flat = lambda x: x.flatten(0, 1).permute(0, 3, 1, 2)  # [B, N, R, R, 3] -> [B*N, 3, R, R]
        fused = torch.cat([self.dino(flat(batch["pixels_dino"]), condition),
                           self.siglip(flat(batch["pixels_siglip"]), condition)], dim=-1)
        patches = self.projector(fused).reshape(b, -1, cfg.llm.width)
        proprio = self.proprio_projector(batch["proprio"].flatten(1))[:, None]
        bos = embed(torch.full((b, 1), cfg.bos_id, dtype=torch.long, device=prompt.device))
        actions = torch.zeros(b, cfg.num_action_tokens, cfg.llm.width, dtype=prompt.dtype, device=prompt.device)
        sequence = torch.cat([bos, patches, proprio, prompt, actions], dim=1)
        attention_mask = torch.cat([torch.ones(b, sequence.shape[1] - cfg.num_action_tokens - mask.shape[1],
                                               dtype=mask.dtype, device=mask.device), mask,
                                    torch.ones(b, cfg.num_action_tokens, dtype=mask.dtype, device=mask.device)], 1)
        hidden = self.llm.model(inputs_embeds=sequence, attention_mask=attention_mask).last_hidden_state
        action_hidden = hidden[:, -cfg.num_action_tokens:].reshape(b, cfg.chunk, -1)
        return self.action_head(action_hidden)


def random_batch(config: VLAConfig, batch_size: int, num_images: int, prompt_length: int, device, dtype) -> dict:
    r = config.image_size
    g = torch.Generator(device="cpu").manual_seed(batch_size * 100 + num_images)
    pixels = lambda: torch.randn(batch_size, num_images, r, r, 3, generator=g).to(device, dtype)
    return {"pixels_dino": pixels(), "pixels_siglip": pixels(),
            "tokens": torch.randint(3, config.llm.vocab_size, (batch_size, prompt_length), generator=g).to(device),
            "token_mask": torch.ones(batch_size, prompt_length, dtype=torch.long, device=device),
            "proprio": torch.randn(batch_size, config.proprio_history, PROPRIO_FEATURES, generator=g).to(device, dtype),
            "actions": torch.randn(batch_size, config.chunk, config.action_dim, generator=g).to(device, torch.float32)}


def lora_targets(model: PeerVLA, scope: str) -> str:
    """A peft regex naming every adapted nn.Linear: OFT's all-linear minus the modules trained in full."""
    roots = ("llm.model.layers.",) if scope == "llm" else ("llm.model.layers.", "dino.vit.blocks.", "siglip.vit.blocks.", "projector.")
    names = [name for name, module in model.named_modules()
             if isinstance(module, nn.Linear) and name.startswith(roots) and ".gamma" not in name and ".beta" not in name]
    return "^(" + "|".join(re.escape(name) for name in names) + ")$"


def _sync(device):
    return (lambda _: torch.cuda.synchronize()) if device.type == "cuda" else (lambda _: None)


def _peak_reset(device):
    if device.type == "cuda":
        gc.collect()
        torch.cuda.empty_cache()
        torch.cuda.reset_peak_memory_stats()


def _peak_gib(device):
    return torch.cuda.max_memory_allocated() / 2 ** 30 if device.type == "cuda" else None


def bench_inference(model, config, args, device, dtype) -> list[dict]:
    rows = []
    model.eval()
    for n in args.images:
        batch = random_batch(config, 1, n, args.prompt_length, device, dtype)
        _peak_reset(device)
        with torch.inference_mode():
            timing = time_calls(lambda: model(batch), _sync(device), warmup=args.warmup, iters=args.iters,
                                desc=f"peer infer {n} img")
        flops = count_flops(config, batch_size=1, num_images=n, prompt_length=args.prompt_length,
                            lora=False, hand_head=False).forward
        rows.append({"images": n, "batch": 1, **timing, "flops": flops, "peak_gib": _peak_gib(device),
                     "tflops_per_s": flops / timing["median_s"] / 1e12})
        print(f"peer infer  images={n}  {1e3 * timing['median_s']:.1f} ms")
    return rows


def bench_training(model, config, args, device, dtype) -> list[dict]:
    from peft import LoraConfig, get_peft_model

    peft_model = get_peft_model(model, LoraConfig(r=config.lora.rank, lora_alpha=config.lora.alpha, lora_dropout=0.0,
                                                  target_modules=lora_targets(model, args.lora_scope)))
    for name, param in peft_model.named_parameters():
        if any(part in name for part in (".gamma.", ".beta.", "proprio_projector.", "action_head.")):
            param.requires_grad_(True)
    trainable = [p for p in peft_model.parameters() if p.requires_grad]
    optimizer = torch.optim.AdamW(trainable, lr=3e-4)
    peft_model.train()

    def step(batch):
        loss = F.l1_loss(peft_model(batch).float(), batch["actions"])
        loss.backward()
        optimizer.step()
        optimizer.zero_grad(set_to_none=True)
        return loss

    rows = []
    for n in args.train_images:
        batch = random_batch(config, args.batch_size, n, args.prompt_length, device, dtype)
        flops = count_flops(config, batch_size=args.batch_size, num_images=n, prompt_length=args.prompt_length,
                            lora=True, hand_head=False).train_step
        _peak_reset(device)
        row = {"images": n, "batch": args.batch_size, "lora_scope": args.lora_scope, "flops": flops,
               "trainable_params": sum(p.numel() for p in trainable)}
        try:
            timing = time_calls(lambda: step(batch), _sync(device), warmup=args.warmup, iters=args.train_iters,
                                desc=f"peer train {n} img")
            row |= {**timing, "samples_per_s": args.batch_size / timing["median_s"], "peak_gib": _peak_gib(device),
                    "tflops_per_s": flops / timing["median_s"] / 1e12}
            print(f"peer train  images={n} batch={args.batch_size}  {1e3 * timing['median_s']:.0f} ms/step  "
                  f"{row['samples_per_s']:.1f} samples/s  peak {row['peak_gib']} GiB")
        except torch.OutOfMemoryError as error:
            row |= {"oom": True, "error": str(error).splitlines()[0], "peak_gib": _peak_gib(device)}
            print(f"peer train  images={n} batch={args.batch_size}  out of memory")
        optimizer.zero_grad(set_to_none=True)
        rows.append(row)
    return rows


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="paper")
    parser.add_argument("--images", type=int, nargs="*", default=[1, 2, 4])
    parser.add_argument("--train-images", type=int, nargs="*", default=[2, 4])
    parser.add_argument("--batch-size", type=int, default=6)
    parser.add_argument("--prompt-length", type=int, default=32)
    parser.add_argument("--lora-rank", type=int, default=None, help="default: the size's own")
    parser.add_argument("--lora-scope", choices=("all", "llm"), default="all")
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--train-iters", type=int, default=10)
    parser.add_argument("--memory-gib", type=float, default=None,
                        help="cap PyTorch's device memory (an 80 GB card's budget measured on a larger card)")
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)

    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if args.memory_gib and device.type == "cuda":
        total = torch.cuda.get_device_properties(device).total_memory
        torch.cuda.set_per_process_memory_fraction(min(1.0, args.memory_gib * 2 ** 30 / total))
    dtype = torch.bfloat16
    config = get_config(args.size) if args.lora_rank is None else get_config(args.size, lora=LoRAConfig(rank=args.lora_rank))
    torch.manual_seed(0)
    with torch.device(device):
        previous = torch.get_default_dtype()
        torch.set_default_dtype(dtype)
        model = PeerVLA(config)
        torch.set_default_dtype(previous)
    record = environment({"benchmark": "peer_torch", "size": args.size, "prompt_length": args.prompt_length,
                          "device": torch.cuda.get_device_name() if device.type == "cuda" else "cpu",
                          "memory_cap_gib": args.memory_gib,
                          "params": sum(p.numel() for p in model.parameters())})
    record["inference"] = bench_inference(model, config, args, device, dtype) if args.images else []
    record["training"] = bench_training(model, config, args, device, dtype) if args.train_images else []
    write_json(args.out, record)
    return record


if __name__ == "__main__":
    main()
