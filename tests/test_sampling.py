import torch

from pipeline.sampling import stratified_samples


def test_one_sample_inside_each_bin_sorted():
    torch.manual_seed(0)
    near, far = torch.tensor([2.0, 1.0]), torch.tensor([6.0, 3.0])
    t = stratified_samples(near, far, 8, perturb=True)
    assert t.shape == (2, 8)
    for r in range(2):
        edges = torch.linspace(near[r].item(), far[r].item(), 9)
        assert torch.all(t[r] >= edges[:-1]) and torch.all(t[r] <= edges[1:])
    assert torch.all(t[:, 1:] >= t[:, :-1])


def test_evaluation_samples_are_bin_midpoints():
    t = stratified_samples(torch.tensor([2.0]), torch.tensor([6.0]), 4, perturb=False)
    assert torch.allclose(t, torch.tensor([[2.5, 3.5, 4.5, 5.5]]))
    assert torch.equal(t, stratified_samples(torch.tensor([2.0]), torch.tensor([6.0]), 4, perturb=False))


def test_perturbed_samples_cover_each_bin_uniformly():
    torch.manual_seed(0)
    t = stratified_samples(torch.zeros(20000), torch.ones(20000), 2, perturb=True)
    # bin 0 is [0, 0.5): uniform there has mean 0.25
    assert abs(t[:, 0].mean().item() - 0.25) < 0.01
    assert abs(t[:, 1].mean().item() - 0.75) < 0.01
