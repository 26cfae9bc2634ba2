from peers.keyword_classifier import DSCNN
from peers.mac_count import layer_costs, total_macs
from torch import nn
from traj_cnn.runtime.model import TrajCNN


def test_table_one_macs_are_the_analytic_per_layer_products():
    costs = {row.name: row for row in layer_costs(TrajCNN(), (129, 71))}
    assert costs["conv1"].macs == 8 * 120 * 65 * (1 * 10 * 7)
    assert costs["conv2"].macs == 256 * 11 * 9 * (8 * 7 * 5)
    assert costs["dense1"].macs == 1536 * 64
    assert costs["dense2"].macs == 64 * 5
    assert costs["pool1"].macs == 0 and costs["norm2"].macs == 0
    assert costs["conv2"].output_shape == (256, 11, 9)
    assert sum(row.parameters for row in costs.values()) == 171_725
    assert total_macs(TrajCNN(), (129, 71)) == 4_368_000 + 7_096_320 + 98_304 + 320


def test_narrower_second_convolution_scales_its_macs():
    wide = total_macs(TrajCNN(conv2_channels=256), (129, 71))
    narrow = total_macs(TrajCNN(conv2_channels=32), (129, 71))
    assert narrow == 4_368_000 + 32 * 11 * 9 * 280 + 32 * 6 * 64 + 320
    assert narrow < wide


def test_depthwise_convolution_is_counted_per_channel():
    depthwise = nn.Conv2d(16, 16, 3, padding=1, groups=16)
    assert total_macs(depthwise, (16, 10, 10)) == 16 * 10 * 10 * 9
    pointwise = nn.Conv2d(16, 32, 1)
    assert total_macs(pointwise, (16, 10, 10)) == 32 * 10 * 10 * 16


def test_dscnn_macs_add_up_over_its_blocks():
    model = DSCNN((40, 71), 10)
    maps = 20 * 36
    expected = maps * 64 * 40 + 4 * (maps * 64 * 9 + maps * 64 * 64) + 64 * 10
    assert total_macs(model, (40, 71)) == expected
    assert model.training  # counting leaves the mode as it was
