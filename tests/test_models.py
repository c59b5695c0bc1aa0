import torch
from model_fixtures import nerf

from pipeline.checkpoint import model_from_state
from pipeline.encoding import encoded_size
from pipeline.fields import MLPField
from pipeline.models import MODELS


def test_nerf_model_architecture_as_in_the_seed():
    in_dim = encoded_size(3, 10)
    field = MLPField(in_dim)
    widths = [(layer.in_features, layer.out_features) for layer in field.layers]
    assert len(widths) == 8
    assert all(out == 256 for _, out in widths)
    # the encoded input is re-concatenated in the middle (before the 5th layer)
    assert widths[0][0] == in_dim and widths[4][0] == 256 + in_dim
    assert all(w[0] == 256 for i, w in enumerate(widths) if i not in (0, 4))
    assert (field.head.in_features, field.head.out_features) == (256, 4)


def test_density_non_negative_and_colour_in_unit_range():
    torch.manual_seed(0)
    model = nerf()
    sigma, rgb = model.query(torch.randn(500, 3) * 3)
    assert sigma.shape == (500,) and rgb.shape == (500, 3)
    assert torch.all(sigma >= 0) and torch.all((rgb >= 0) & (rgb <= 1))


def pixels_through_one_point(model, point, dirs):
    """Pixels of rays that reach ``point`` from different directions (R, 3), each ray with a
    single sample, at that point: the pixel is α(point)·c(point), seen from each direction."""
    origins = point - 3.0 * dirs
    near, far = torch.full((len(dirs),), 2.0), torch.full((len(dirs),), 4.0)  # the sample: t = 3
    return model(origins, dirs, near, far, num_samples=1, perturb=False, background=None)["rgb"]


def test_position_only_output_does_not_depend_on_view_direction():
    torch.manual_seed(0)
    point = torch.tensor([[0.3, -0.2, 0.1]])
    dirs = torch.nn.functional.normalize(torch.tensor([[1.0, 0.5, -1.0], [-0.7, 1.0, 0.4], [0.0, -1.0, 0.2]]), dim=-1)
    for view_dependence in (False, True):
        torch.manual_seed(0)
        model = nerf(depth=4, width=32, pe_freqs=4, view_dependence=view_dependence)
        with torch.no_grad():  # dense enough that the pixel is mostly the point's colour
            (model.field.sigma_head if view_dependence else model.field.head).bias[0] = 2.0
        rgb = pixels_through_one_point(model, point, dirs)
        assert rgb.min() > 0.1  # the point is seen
        spread = (rgb - rgb[:1]).abs().max().item()
        if view_dependence:
            assert spread > 1e-3, spread  # the check can tell: a view-dependent colour changes
        else:
            assert spread < 1e-5, spread


def test_checkpoint_round_trip_rebuilds_an_identical_model(tmp_path):
    torch.manual_seed(0)
    model = nerf(depth=4, width=32, skip=2, pe_freqs=3, include_input=False)
    state = {"model_name": model.name, "model_spec": model.spec(), "model": model.state_dict()}
    torch.save(state, tmp_path / "m.pt")
    loaded = model_from_state(torch.load(tmp_path / "m.pt", weights_only=True))
    x = torch.randn(10, 3)
    for a, b in zip(model.query(x), loaded.query(x)):
        assert torch.equal(a, b)
    assert "nerf" in MODELS


def test_a_checkpoint_this_version_cannot_rebuild_says_to_retrain(tmp_path):
    import pytest

    from pipeline import PipelineError

    model = nerf(depth=4, width=32, skip=2, pe_freqs=3, include_input=False)
    good = {"model_name": model.name, "model_spec": model.spec(), "model": model.state_dict()}
    older = dict(good, model_spec={**model.spec(), "width": 16})  # weights of another shape
    unknown = dict(good, model_name="mipnerf")
    for state in (older, unknown):
        with pytest.raises(PipelineError, match=r"old\.pt.*Retrain it"):
            model_from_state(state, tmp_path / "old.pt")
