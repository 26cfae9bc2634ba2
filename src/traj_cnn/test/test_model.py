import pytest
import torch
from traj_cnn.errors import TrajCnnError
from traj_cnn.runtime.features import FeatureConfig
from traj_cnn.runtime.model import TrajCNN, geometry_for

torch.set_num_threads(1)

# Table I, layer by layer: (layer, output shape (channels, rows, frames), trainable params).
TABLE_ONE = [
    ("input", (1, 129, 71), 0),
    ("conv1+relu", (8, 120, 65), 568),
    ("pool1", (8, 17, 13), 0),
    ("norm1", (8, 17, 13), 16),
    ("conv2+relu", (256, 11, 9), 71_936),
    ("pool2", (256, 2, 3), 0),
    ("norm2", (256, 2, 3), 512),
    ("flatten", (1536,), 0),
    ("dense1+relu", (64,), 98_368),
    ("dropout", (64,), 0),
    ("dense2+relu", (5,), 325),
]


def test_default_model_has_the_papers_171725_trainable_parameters():
    assert TrajCNN().trainable_parameter_count() == 171_725


def test_every_layer_matches_table_one():
    assert TrajCNN().layer_table() == TABLE_ONE


@pytest.mark.parametrize("width, expected", [(32, 22_317), (128, 86_349), (256, 171_725)])
def test_second_conv_width_is_a_constructor_argument(width, expected):
    model = TrajCNN(conv2_channels=width)
    assert model.conv2.out_channels == width
    assert model.trainable_parameter_count() == expected


def test_batch_output_is_five_non_negative_values():
    model = TrajCNN().eval()
    with torch.no_grad():
        output = model(torch.randn(3, 129, 71) * 5)
    assert output.shape == (3, 5)
    assert torch.all(output >= 0)


@pytest.mark.parametrize("config", [
    FeatureConfig("log_mel", n_mels=40), FeatureConfig("log_mel", n_mels=64),
    FeatureConfig("mfcc", n_mfcc=13), FeatureConfig("mfcc", n_mfcc=20),
])
def test_other_features_get_a_network_ending_in_table_ones_two_by_three_map(config):
    model = TrajCNN(config.shape)
    shapes = dict((name, shape) for name, shape, _ in model.layer_table())
    assert shapes["input"] == (1, *config.shape)
    assert shapes["pool2"] == (256, 2, 3)
    assert shapes["dense2+relu"] == (5,)


def test_geometry_for_table_one_input_is_table_one():
    geometry = geometry_for((129, 71))
    assert geometry.conv1_kernel == (10, 7)
    assert geometry.pool1 == (7, 5)
    assert geometry.conv2_kernel == (7, 5)
    assert geometry.pool2 == (5, 3)


def test_too_small_feature_is_refused_with_advice():
    with pytest.raises(TrajCnnError, match="too small"):
        TrajCNN((1, 71))


def test_leaky_final_activation_only_while_training():
    torch.manual_seed(0)
    model = TrajCNN(final_leak_slope=0.1, dropout=0.0)
    with torch.no_grad():
        model.dense2.bias.fill_(-10.0)  # push every output negative
        features = torch.randn(4, 129, 71)
        model.train()
        assert torch.all(model(features) < 0)
        model.eval()
        assert torch.all(model(features) == 0)


def test_glorot_uniform_init_and_zero_biases():
    model = TrajCNN()
    fan_in, fan_out = 1536, 64
    bound = (6 / (fan_in + fan_out)) ** 0.5
    assert model.dense1.weight.abs().max() <= bound
    assert model.dense1.weight.abs().max() > 0.9 * bound
    assert torch.all(model.dense1.bias == 0)


def test_freeze_all_but_last_leaves_only_the_last_dense_layer_trainable():
    model = TrajCNN()
    model.freeze_all_but_last()
    trainable = [name for name, p in model.named_parameters() if p.requires_grad]
    assert trainable == ["dense2.weight", "dense2.bias"]
    model.train()
    assert not model.norm1.training and not model.norm2.training
    assert model.dense1.training


def test_config_round_trip_rebuilds_the_same_architecture():
    model = TrajCNN((40, 71), conv2_channels=128, dropout=0.3, final_leak_slope=0.02)
    again = TrajCNN.from_config(model.config())
    assert again.layer_table() == model.layer_table()
    assert again.config() == model.config()
