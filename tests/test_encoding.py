import math

import torch

from pipeline.encoding import encoded_size, positional_encoding


def test_n2_l4_gives_16_dims():
    x = torch.rand(5, 2)
    assert positional_encoding(x, 4, include_input=False).shape == (5, 16)
    assert encoded_size(2, 4, include_input=False) == 16
    assert positional_encoding(x, 4, include_input=True).shape == (5, 18)


def test_values_match_the_formula_by_hand():
    x = torch.tensor([[0.25, -0.5]])
    enc = positional_encoding(x, 2, include_input=True)[0]
    # Layout: x, then for each octave l: sin(2^l π x) for all dims, cos(2^l π x) for all dims.
    expected = [
        0.25,
        -0.5,
        math.sin(math.pi * 0.25),
        math.sin(-math.pi * 0.5),
        math.cos(math.pi * 0.25),
        math.cos(-math.pi * 0.5),
        math.sin(2 * math.pi * 0.25),
        math.sin(-2 * math.pi * 0.5),
        math.cos(2 * math.pi * 0.25),
        math.cos(-2 * math.pi * 0.5),
    ]
    assert torch.allclose(enc, torch.tensor(expected), atol=1e-6)


def test_any_input_dimension_and_leading_batch_dims():
    x = torch.rand(3, 7, 5)
    enc = positional_encoding(x, 3)
    assert enc.shape == (3, 7, encoded_size(5, 3))
    # the encoding is elementwise: the first row encoded alone gives the same numbers
    assert torch.allclose(positional_encoding(x[1, 2], 3), enc[1, 2])


def test_zero_frequencies_is_identity_or_empty():
    x = torch.rand(4, 3)
    assert positional_encoding(x, 0, include_input=True) is x  # x itself: no copy to make
    assert positional_encoding(x, 0, include_input=False).shape == (4, 0)
