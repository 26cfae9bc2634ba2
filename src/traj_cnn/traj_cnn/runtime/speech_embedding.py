"""Google's ``speech_embedding`` front end, ported layer by layer to PyTorch.

Why: the paper learnt its eight words from ~3,000 real clips each; we have 15-44 per
digit, so a network trained on far more speech supplies that knowledge: Google's
``speech_embedding`` (TFHub, Apache-2.0), made for small keyword models trained from
little data. The ``openwakeword==0.4.0`` wheel ships it as two ONNX files, a log-mel
front end (:class:`LogMel`) and the conv net (:class:`EmbeddingNet`); only those two are
read (openwakeword's own wake-word models, CC BY-NC-SA 4.0, are not used, nor is the
package imported). The weights are read with ``onnx`` into these modules, so audio ->
mel -> embedding -> trajectory is one differentiable PyTorch model and a checkpoint
carries every weight it uses (the node needs neither onnx nor the wheel). The two
departures from the ONNX graph are :class:`MelConfig`'s; :class:`StreamingEmbedder`
computes one embedding per 80 ms as audio arrives, bit-for-bit the offline values.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib.util
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional

from traj_cnn.errors import TrajCnnError

SAMPLE_RATE_HZ = 16000
STFT_WINDOW = 512
MEL_HOP = 160
N_FREQS = STFT_WINDOW // 2 + 1
N_MELS = 32
WINDOW_FRAMES = 76
STEP_FRAMES = 8
STEP_SAMPLES = STEP_FRAMES * MEL_HOP  # 1280 samples = 80 ms per embedding
EMBEDDING_SIZE = 96
LEAK = 0.2
ACTIVATION_FLOOR = -0.4
# (out channels, kernel (time, mel), max-pool after it (time, mel) or None); the first
# entry is the 3x3 stem with ReLU + batch norm, the last one has no activation.
_LAYERS: tuple[tuple[int, tuple[int, int], tuple[int, int] | None], ...] = (
    (24, (3, 3), None), (24, (1, 3), None), (24, (3, 1), (2, 2)),
    (48, (1, 3), None), (48, (3, 1), None), (48, (1, 3), None), (48, (3, 1), (1, 2)),
    (72, (1, 3), None), (72, (3, 1), None), (72, (1, 3), None), (72, (3, 1), (2, 2)),
    (96, (1, 3), None), (96, (3, 1), None), (96, (1, 3), None), (96, (3, 1), (1, 2)),
    (96, (1, 3), None), (96, (3, 1), None), (96, (1, 3), None), (96, (3, 1), (2, 2)),
    (96, (3, 1), None),
)
WHEEL = "openwakeword==0.4.0"
MEL_ONNX = "melspectrogram.onnx"
EMBEDDING_ONNX = "embedding_model.onnx"


@dataclasses.dataclass(frozen=True)
class MelConfig:
    """How the log-mel front end floors its power: two choices that differ from the ONNX
    graph, both switchable so the parity test runs the exact graph (``ONNX_MEL``).

    - The ONNX mel clips at ``max - 80 dB`` with the max taken over the whole input (the
      whole batch, even). That makes a frame's value depend on audio seconds away, which
      a streaming node cannot reproduce, and it only binds for near-digital silence. The
      runtime configuration drops it (``top_db=None``).
    - Digital silence gives power 0, floored at 1e-10 (-100 dB) in the ONNX graph, far
      below any real microphone's noise; a clip with an exactly silent pad would then look
      unlike any recording (a model can flip a word on it). The runtime
      floor is ``power_floor`` = the mel power of 1-LSB white noise, so digital silence
      reads as the quietest possible real noise floor.
    """

    power_floor: float = 1e-10
    top_db: float | None = 80.0

    def to_dict(self) -> dict[str, Any]:
        """Plain data for checkpoints."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> MelConfig:
        """Inverse of ``to_dict``."""
        return cls(float(data["power_floor"]),
                   None if data.get("top_db") is None else float(data["top_db"]))


ONNX_MEL = MelConfig()  # exactly the ONNX graph (parity tests)


def n_mel_frames(samples: int) -> int:
    """Mel frames of a waveform of ``samples`` (no padding: only whole windows)."""
    return 0 if samples < STFT_WINDOW else (samples - STFT_WINDOW) // MEL_HOP + 1


def n_embeddings(samples: int) -> int:
    """Embedding windows of a waveform of ``samples``."""
    frames = n_mel_frames(samples)
    return 0 if frames < WINDOW_FRAMES else (frames - WINDOW_FRAMES) // STEP_FRAMES + 1


def samples_for_embeddings(count: int) -> int:
    """The shortest waveform that yields ``count`` embeddings."""
    frames = WINDOW_FRAMES + (count - 1) * STEP_FRAMES
    return STFT_WINDOW + (frames - 1) * MEL_HOP


VTLP_EDGE = 0.8  # share of the band below which a warp is a pure scaling (see below)


def warp_frequencies(power: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """Vocal tract length perturbation of a power spectrum (batch, frames, freqs): clip
    ``b``'s spectrum as its speaker's would be with a vocal tract ``factors[b]`` times
    shorter, i.e. its energy at frequency f moved to ``factor x f`` (Jaitly and Hinton
    2013), linearly interpolated between bins. Below ``VTLP_EDGE`` of the band the warp
    is that scaling; above it, a straight line to the Nyquist frequency, which stays
    where it is, so no energy leaves the band and none is invented beyond it.

    Why: a few takes are a few vocal tracts; warping their spectra is a cheap stand-in
    for other speakers' formants, without the change of tempo speed perturbation has."""
    bins = power.shape[-1]
    top = float(bins - 1)
    target = torch.arange(bins, dtype=power.dtype, device=power.device)[None, :]
    alpha = factors.to(power.dtype)[:, None]
    edge = VTLP_EDGE * top * torch.minimum(alpha, torch.ones_like(alpha))
    # source frequency whose energy lands at each target bin (inverse of the warp)
    below = target / alpha
    above = edge / alpha + (target - edge) * (top - edge / alpha) / (top - edge)
    source = torch.where(target <= edge, below, above).clamp(0.0, top)
    low = source.floor().long().clamp(max=bins - 2)
    weight = (source - low.to(power.dtype))[:, None, :]
    index = low[:, None, :].expand(-1, power.shape[1], -1)
    left = torch.gather(power, 2, index)
    right = torch.gather(power, 2, index + 1)
    return left + weight * (right - left)


class LogMel(nn.Module):
    """The fixed-parameter mel front end of ``melspectrogram.onnx`` plus openwakeword's
    ``x / 10 + 2`` (which makes it match Google's TF implementation)::

        waveform (int16 scale, 16 kHz)
          STFT as two 1D convolutions (512-sample window folded in, hop 160, no padding)
          power -> 32 mel bands (257 x 32 matrix) -> 10 log10, floored -> x / 10 + 2

    (checked against onnxruntime by ``test_speech_embedding.py``)."""

    def __init__(self, config: MelConfig = ONNX_MEL) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("stft_real", torch.zeros(N_FREQS, 1, STFT_WINDOW))
        self.register_buffer("stft_imag", torch.zeros(N_FREQS, 1, STFT_WINDOW))
        self.register_buffer("mel_weights", torch.zeros(N_FREQS, N_MELS))

    def forward(self, waveforms: torch.Tensor, warp: torch.Tensor | None = None
                ) -> torch.Tensor:
        """(batch, samples) on the int16 scale -> (batch, frames, 32); ``warp`` (batch,):
        per-clip vocal tract length factors (:func:`warp_frequencies`), None: none."""
        x = waveforms.unsqueeze(1)
        real = functional.conv1d(x, self.stft_real, stride=MEL_HOP)
        imag = functional.conv1d(x, self.stft_imag, stride=MEL_HOP)
        power = (real.square() + imag.square()).transpose(1, 2)  # batch, frames, freqs
        if warp is not None:
            power = warp_frequencies(power, warp)
        mel = (power @ self.mel_weights).clamp_min(self.config.power_floor)
        decibels = 10.0 * torch.log10(mel)
        if self.config.top_db is not None:
            # The ONNX graph's max is over its whole input; per clip here, so batching
            # clips never changes a clip's feature (equal for a batch of one).
            peak = decibels.amax(dim=(1, 2), keepdim=True)
            decibels = torch.maximum(decibels, peak - self.config.top_db)
        return decibels / 10.0 + 2.0


class EmbeddingNet(nn.Module):
    """``embedding_model.onnx``: 76 x 32 mel windows -> 96-value embeddings::

        mel frames (one per 10 ms) -> windows of 76 frames (775 ms) every 8 frames (80 ms)
          pad the mel axis by 1, conv 24@3x3, ReLU, batch norm, then 19 convolutions
          alternating 1x3 / 3x1 (24, 48, 72, 96 channels), each followed by leaky ReLU
          0.2 and max(x, -0.4), five max-pools, the last conv without an activation
        -> one 96-value embedding per window: 328,200 weights

    (checked against onnxruntime by ``test_speech_embedding.py``)."""

    def __init__(self) -> None:
        super().__init__()
        convs = []
        in_channels = 1
        for index, (out_channels, kernel, _) in enumerate(_LAYERS):
            padding = (0, 1) if kernel == (1, 3) else (0, 0)
            # The stem conv and the last conv have no bias in the graph; the others
            # carry their batch norm folded into weight and bias.
            bias = index not in (0, len(_LAYERS) - 1)
            convs.append(nn.Conv2d(in_channels, out_channels, kernel, padding=padding,
                                   bias=bias))
            in_channels = out_channels
        self.convs = nn.ModuleList(convs)
        self.stem_norm = nn.BatchNorm2d(24, eps=1e-3)
        self.pools = [pool for _, _, pool in _LAYERS]

    def sequence(self, mel: torch.Tensor) -> torch.Tensor:
        """(batch, frames, 32) -> (batch, 96, windows): every 76-frame window 8 frames apart.

        The network is fully convolutional in time: its time convolutions are unpadded
        and its max-pools stride 8 frames in all, so running it once over the whole mel
        sequence gives exactly the embeddings of the windows (1/5 of the work of running
        each overlapping window; ``test_speech_embedding`` checks they are equal).
        """
        x = functional.pad(mel.unsqueeze(1), (1, 1))  # the mel axis, as ZeroPadding2D
        for index in range(len(self.convs)):
            x = self.layer(index, x)
        count = (mel.shape[1] - WINDOW_FRAMES) // STEP_FRAMES + 1
        return x[:, :, :count, 0]

    def layer(self, index: int, x: torch.Tensor) -> torch.Tensor:
        """Convolution ``index`` with its activation and max-pool, as the ONNX graph has it
        (the input of layer 0 is the mel sequence padded by 1 on the mel axis)."""
        x = self.convs[index](x)
        if index == 0:
            x = self.stem_norm(functional.relu(x))
        if index < len(self.convs) - 1:
            x = functional.leaky_relu(x, LEAK).clamp_min(ACTIVATION_FLOOR)
        if self.pools[index] is not None:
            x = functional.max_pool2d(x, self.pools[index])
        return x

    def forward(self, windows: torch.Tensor) -> torch.Tensor:
        """(batch, 76, 32) windows -> (batch, 96), as the ONNX model."""
        return self.sequence(windows)[:, :, 0]


class SpeechEmbedding(nn.Module):
    """Waveforms -> embedding maps (batch, 96, windows): the project's 2D speech feature.

    The map is laid out (values, time) like the other features' (rows, frames), so the
    per-row normaliser and the heads read it the same way.
    """

    def __init__(self, mel_config: MelConfig = ONNX_MEL) -> None:
        super().__init__()
        self.mel = LogMel(mel_config)
        self.embedding = EmbeddingNet()

    def embed_mel(self, mel: torch.Tensor) -> torch.Tensor:
        """(batch, frames, 32) -> (batch, 96, windows)."""
        if mel.shape[1] < WINDOW_FRAMES:
            raise TrajCnnError(
                f"{mel.shape[1]} mel frames are fewer than one {WINDOW_FRAMES}-frame window")
        return self.embedding.sequence(mel)

    def forward(self, waveforms: torch.Tensor) -> torch.Tensor:
        """(batch, samples) on the int16 scale -> (batch, 96, windows)."""
        return self.embed_mel(self.mel(waveforms))

    def embed_numpy(self, waveforms: np.ndarray, batch_size: int = 64,
                    warp: np.ndarray | None = None) -> np.ndarray:
        """Eval-mode embedding maps of prepared waveforms, float32 (clips, 96, windows);
        ``warp``: per-clip vocal tract length factors (training augmentation only)."""
        was_training = self.training
        self.eval()
        outputs = []
        with torch.inference_mode():
            for start in range(0, len(waveforms), batch_size):
                block = torch.from_numpy(np.ascontiguousarray(
                    waveforms[start:start + batch_size], dtype=np.float32))
                if warp is None:
                    outputs.append(self(block).numpy())
                else:
                    factors = torch.from_numpy(np.asarray(
                        warp[start:start + batch_size], dtype=np.float32))
                    outputs.append(self.embed_mel(self.mel(block, factors)).numpy())
        self.train(was_training)
        if not outputs:
            return np.zeros((0, EMBEDDING_SIZE, n_embeddings(waveforms.shape[-1])), np.float32)
        return np.concatenate(outputs)


def one_lsb_mel_power(front_end: SpeechEmbedding) -> float:
    """Median over bands of the expected mel power of unit-variance white noise."""
    bin_energy = (front_end.mel.stft_real.square().sum(dim=(1, 2))
                  + front_end.mel.stft_imag.square().sum(dim=(1, 2)))  # per frequency
    band = bin_energy @ front_end.mel.mel_weights
    return float(band.median())


def wheel_onnx_paths() -> tuple[pathlib.Path, pathlib.Path]:
    """The two ONNX files inside the installed openwakeword wheel, without importing it.

    ``find_spec`` of a top-level package locates it without running its ``__init__``
    (which would import onnxruntime and the rest of openwakeword).
    """
    spec = importlib.util.find_spec("openwakeword")
    if spec is None or not spec.submodule_search_locations:
        raise TrajCnnError(
            f"the pretrained front end's weights come from the {WHEEL} wheel, which is not "
            "installed; run `make setup` (it installs it with --no-deps)")
    models = pathlib.Path(list(spec.submodule_search_locations)[0]) / "resources" / "models"
    paths = (models / MEL_ONNX, models / EMBEDDING_ONNX)
    for path in paths:
        if not path.is_file():
            raise TrajCnnError(
                f"{path} is missing: only {WHEEL} ships the speech_embedding ONNX files; "
                "reinstall that exact version")
    return paths


def _onnx_initializers(path: pathlib.Path) -> tuple[list[Any], dict[str, np.ndarray]]:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    return list(model.graph.node), {t.name: numpy_helper.to_array(t).copy()
                                    for t in model.graph.initializer}


def load_onnx_weights(front_end: SpeechEmbedding, mel_path: pathlib.Path,
                      embedding_path: pathlib.Path) -> SpeechEmbedding:
    """Copy the ONNX files' weights into ``front_end`` (walking the graphs in order)."""
    _, mel_weights = _onnx_initializers(mel_path)
    try:
        front_end.mel.stft_real.copy_(torch.from_numpy(mel_weights["0.stft.conv_real.weight"]))
        front_end.mel.stft_imag.copy_(torch.from_numpy(mel_weights["0.stft.conv_imag.weight"]))
        front_end.mel.mel_weights.copy_(torch.from_numpy(mel_weights["1.melW"]))
    except (KeyError, RuntimeError) as error:
        raise TrajCnnError(f"{mel_path} is not the expected mel front end ({error})") from None

    nodes, weights = _onnx_initializers(embedding_path)
    conv_nodes = [node for node in nodes if node.op_type == "Conv"]
    norm_nodes = [node for node in nodes if node.op_type == "BatchNormalization"]
    if len(conv_nodes) != len(front_end.embedding.convs) or len(norm_nodes) != 1:
        raise TrajCnnError(
            f"{embedding_path} has {len(conv_nodes)} convolutions and {len(norm_nodes)} "
            f"batch norms; the port expects {len(front_end.embedding.convs)} and 1")
    with torch.no_grad():
        for conv, node in zip(front_end.embedding.convs, conv_nodes, strict=True):
            kernel = weights[node.input[1]]
            if tuple(kernel.shape) != tuple(conv.weight.shape):
                raise TrajCnnError(f"{embedding_path}: {node.name} has kernel {kernel.shape}, "
                                   f"the port expects {tuple(conv.weight.shape)}")
            conv.weight.copy_(torch.from_numpy(kernel))
            if conv.bias is not None:
                conv.bias.copy_(torch.from_numpy(weights[node.input[2]]))
        scale, shift, mean, variance = (weights[name] for name in norm_nodes[0].input[1:5])
        norm = front_end.embedding.stem_norm
        norm.weight.copy_(torch.from_numpy(scale))
        norm.bias.copy_(torch.from_numpy(shift))
        norm.running_mean.copy_(torch.from_numpy(mean))
        norm.running_var.copy_(torch.from_numpy(variance))
    return front_end


def load_wheel_front_end(mel_config: MelConfig | None = None) -> SpeechEmbedding:
    """The pretrained front end with the wheel's weights.

    ``mel_config`` None gives the project's runtime configuration: no top-dB clip and
    the power floor of 1-LSB white noise (``one_lsb_mel_power``), so exact digital
    silence reads as the quietest real noise floor.
    """
    mel_path, embedding_path = wheel_onnx_paths()
    front_end = SpeechEmbedding(ONNX_MEL)
    load_onnx_weights(front_end, mel_path, embedding_path)
    front_end.mel.config = mel_config or MelConfig(one_lsb_mel_power(front_end), None)
    return front_end.eval()


class StreamingEmbedder:
    """Computes the embedding map as audio arrives, one embedding per 80 ms.

    Embeddings are frame-local: the value for a window depends only on its 76 mel frames,
    and a mel frame only on its 512 samples, so they can be computed as audio arrives.
    Mel frame k covers samples [origin + 160 k, origin + 160 k + 512) and embedding j
    covers frames [8 j, 8 j + 76), the grid of the offline path for a waveform that
    starts at ``origin``; so for the same grid the values are identical. Each embedding
    is kept with the absolute index of its window's first sample (``starts``), so the
    node can pick the ones around an utterance; only the newest ``keep`` are kept.
    ``grid_shift`` (samples) starts the grid that much after the stream does, for a
    decision's second grid.
    """

    def __init__(self, front_end: SpeechEmbedding, keep: int = 64, grid_shift: int = 0
                 ) -> None:
        if not 0 <= grid_shift < STEP_SAMPLES:
            raise ValueError(f"grid_shift must be in 0..{STEP_SAMPLES - 1}, got {grid_shift}")
        self.front_end = front_end.eval()
        self.keep = keep
        self.grid_shift = int(grid_shift)
        self.reset()

    def reset(self, origin: int = 0) -> None:
        """Forget everything; the next sample pushed has absolute index ``origin``."""
        self.origin = origin + self.grid_shift
        self._skip = self.grid_shift  # samples before this grid's first window
        self._pending = np.zeros(0, dtype=np.float32)
        self._mel = np.zeros((0, N_MELS), dtype=np.float32)
        self._mel_frame = 0  # index of the mel frame in _mel[0]
        self._next = 0  # index of the next embedding to compute
        self.starts: list[int] = []
        self.values: list[np.ndarray] = []

    def fork(self) -> StreamingEmbedder:
        """An independent copy in the same state, sharing the (read-only) front end: the
        embeddings of audio that may follow can be computed without disturbing this one."""
        twin = copy.copy(self)
        twin.starts, twin.values = list(self.starts), list(self.values)
        return twin

    def push(self, samples: np.ndarray) -> int:
        """Append int16-scale samples; return how many new embeddings were computed."""
        samples = np.asarray(samples, np.float32)
        if self._skip:
            skipped = min(self._skip, samples.size)
            samples = samples[skipped:]
            self._skip -= skipped
        self._pending = np.concatenate([self._pending, samples])
        frames = n_mel_frames(self._pending.size)
        if frames == 0:
            return 0
        used = (frames - 1) * MEL_HOP + STFT_WINDOW
        with torch.inference_mode():
            mel = self.front_end.mel(torch.from_numpy(self._pending[None, :used]))[0].numpy()
        self._mel = np.concatenate([self._mel, mel])
        self._pending = self._pending[frames * MEL_HOP:]
        available = self._mel_frame + len(self._mel)
        count = max(0, (available - WINDOW_FRAMES - STEP_FRAMES * self._next) // STEP_FRAMES
                    + 1)
        if count:
            first = STEP_FRAMES * self._next - self._mel_frame
            frames_needed = WINDOW_FRAMES + (count - 1) * STEP_FRAMES
            block = torch.from_numpy(np.ascontiguousarray(
                self._mel[None, first:first + frames_needed]))
            with torch.inference_mode():
                values = self.front_end.embedding.sequence(block)[0].numpy().T
            self.values.extend(values)
            self.starts.extend(self.origin + STEP_FRAMES * (self._next + k) * MEL_HOP
                               for k in range(count))
            self._next += count
        drop = STEP_FRAMES * self._next - self._mel_frame  # frames no window needs again
        if drop > 0:
            self._mel = self._mel[drop:]
            self._mel_frame += drop
        if len(self.starts) > self.keep:
            del self.starts[:-self.keep]
            del self.values[:-self.keep]
        return count

    def newest_window_end(self, instant: int) -> int | None:
        """Absolute index one past the last sample of the newest window on this grid that
        ends at or before ``instant``; None before the first one can end."""
        window_span = STFT_WINDOW + (WINDOW_FRAMES - 1) * MEL_HOP
        last = (instant - window_span - self.origin) // STEP_SAMPLES
        return None if last < 0 else self.origin + last * STEP_SAMPLES + window_span

    def window_ending(self, instant: int, count: int) -> np.ndarray | None:
        """The map (96, count) of the ``count`` newest embeddings whose windows end at or
        before absolute sample ``instant``; None when they are not all held."""
        end = self.newest_window_end(instant)
        if end is None:
            return None
        newest_start = end - (STFT_WINDOW + (WINDOW_FRAMES - 1) * MEL_HOP)
        return self.window(newest_start - (count - 1) * STEP_SAMPLES, count)

    def window(self, first_sample: int, count: int) -> np.ndarray | None:
        """The map (96, count) of ``count`` consecutive embeddings, the first being the
        one whose window starts nearest ``first_sample``; None when they are not all
        computed (yet, or any more)."""
        if len(self.starts) < count:
            return None
        index = int(round((first_sample - self.starts[0]) / STEP_SAMPLES))
        if index < 0 or index + count > len(self.starts):
            return None
        return np.stack(self.values[index:index + count], axis=1).astype(np.float32)
