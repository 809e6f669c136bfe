import numpy as np
import pytest
import torch

from tun3d.model.assign import assign_boxes, assign_nearest, assign_walls


def _line(n):
    loc = torch.zeros(n, 3)
    loc[:, 0] = torch.arange(n, dtype=torch.float32)
    return loc


def test_k_nearest_hand_case():
    # centre at x=2.2 on locations 0..9: distances 2 < 3 < 1 < 4 < 0 < 5 < 6 ...
    out = assign_nearest(_line(10), torch.tensor([[2.2, 0.0, 0.0]]), k=6)
    assert out.tolist() == [0] * 6 + [-1] * 4


def test_strict_rule_drops_ties_at_the_boundary():
    # centre at x=2.5: distances 2,3 (0.25), 1,4 (2.25), 0,5 (6.25): the (k+1)-th is tied
    centre = torch.tensor([[2.5, 0.0, 0.0]])
    assert assign_nearest(_line(10), centre, k=2).tolist() == [-1, -1, 0, 0] + [-1] * 6
    # k=3: the 4th smallest (2.25) equals the 3rd -> only the two strictly smaller are kept
    assert assign_nearest(_line(10), centre, k=3).tolist() == [-1, -1, 0, 0] + [-1] * 6
    assert assign_nearest(_line(10), centre, k=4).tolist() == [-1, 0, 0, 0, 0] + [-1] * 5


def test_fewer_locations_than_k_plus_one_drops_the_farthest():
    out = assign_nearest(_line(4), torch.tensor([[0.1, 0.0, 0.0]]), k=6)
    assert out.tolist() == [0, 0, 0, -1]


def test_conflict_goes_to_nearest_centre():
    # both boxes take their 3 nearest; location 2 is in both top-3, nearer to box 1 (x=2.4)
    centres = torch.tensor([[1.0, 0, 0], [2.4, 0, 0]])
    out = assign_nearest(_line(5), centres, k=3)
    # box 0 top-3: {1, 0, 2}; box 1 top-3: {2, 3, 1}(d: 0.16, 0.36, 1.96); 1 -> box 0 (d 0 < 1.96)
    assert out.tolist() == [0, 0, 1, 1, -1]


def test_level_condition():
    loc = torch.cat([_line(10), _line(10)])
    levels = torch.tensor([0] * 10 + [1] * 10)
    boxes = torch.tensor([[2.2, 0, 0, 1, 1, 1], [7.0, 0, 0, 1, 1, 1]])
    labels = torch.tensor([1, 0])
    label2level = torch.tensor([0, 1])
    out = assign_boxes(loc, torch.zeros(20, dtype=torch.long), levels, [boxes], [label2level[labels]], k=2)
    # label 1 -> level 1 only (second half), label 0 -> level 0 only
    expected = [-1] * 20
    expected[10 + 2], expected[10 + 3] = 0, 0
    expected[7] = 1  # 6 and 8 are tied at d=1 = the 3rd smallest: both dropped (strict rule)
    assert out.tolist() == expected


def test_level_with_fewer_allowed_locations_than_k_keeps_all():
    loc = _line(10)
    levels = torch.tensor([0] * 7 + [1] * 3)
    out = assign_boxes(loc, torch.zeros(10, dtype=torch.long), levels, [torch.tensor([[0.0, 0, 0, 1, 1, 1]])],
                       [torch.tensor([1])], k=6)
    assert out.tolist() == [-1] * 7 + [0, 0, 0]


def test_empty_cases():
    assert assign_nearest(_line(3), torch.zeros(0, 3), k=6).tolist() == [-1, -1, -1]
    assert assign_nearest(torch.zeros(0, 3), torch.zeros(2, 3), k=6).shape == (0,)
    zeros = torch.zeros(3, dtype=torch.long)
    assert assign_boxes(_line(3), zeros, zeros, [torch.zeros(0, 6)], [torch.zeros(0, dtype=torch.long)],
                        k=6).tolist() == [-1, -1, -1]
    # a batch where one scene has no locations and another no walls
    # (scene 2's two locations: the farther is dropped, as for one scene with n <= k)
    walls = [torch.zeros(0, 4, 3), torch.rand(2, 4, 3), torch.rand(1, 4, 3)]  # centre x in [0, 1]
    assert assign_walls(_line(3)[:, :2], torch.tensor([2, 0, 2]), walls, k=6).tolist() == [2, -1, -1]


def test_bad_input():
    with pytest.raises(ValueError, match="locations"):
        assign_nearest(torch.zeros(3, 2), torch.zeros(2, 3), k=6)
    with pytest.raises(ValueError, match="k must"):
        assign_nearest(torch.zeros(3, 3), torch.zeros(2, 3), k=0)


def _reference(loc, cen, k, allowed):
    """Loop reference: per object, the allowed locations strictly closer than the (k+1)-th smallest
    distance (over all locations, forbidden ones counting as +inf); then nearest-centre conflicts."""
    n_loc, n_obj = len(loc), len(cen)
    claims = [[] for _ in range(n_loc)]
    for g in range(n_obj):
        d = [float(((loc[i] - cen[g]) ** 2).sum()) if allowed[i, g] else np.inf for i in range(n_loc)]
        kth = sorted(d)[min(k + 1, n_loc) - 1]
        for i in range(n_loc):
            if d[i] < kth:
                claims[i].append((d[i], g))
    return [min(c)[1] if c else -1 for c in claims]


def test_random_against_loop_reference(device):
    rng = np.random.default_rng(0)
    for trial in range(5):
        loc = np.round(rng.uniform(0, 4, (60, 3)) / 0.16) * 0.16  # grid positions (ties happen)
        cen = rng.uniform(0, 4, (5, 3))
        allowed = rng.random((60, 5)) < 0.7
        out = assign_nearest(torch.tensor(loc, device=device), torch.tensor(cen, device=device), 6,
                             torch.tensor(allowed, device=device))
        assert out.cpu().tolist() == _reference(loc, cen, 6, allowed)


def test_walls_on_bev_grid():
    xs, ys = torch.meshgrid(torch.arange(10) * 0.32, torch.arange(10) * 0.32, indexing="ij")
    loc = torch.stack([xs.reshape(-1), ys.reshape(-1)], 1)
    wall = torch.tensor([[[0.0, 1.0, 0], [3.0, 1.0, 0], [0.0, 1.0, 2.5], [3.0, 1.0, 2.5]]])
    out = assign_walls(loc, torch.zeros(len(loc), dtype=torch.long), [wall], k=6)
    centre = np.array([1.5, 1.0])
    d = ((loc.numpy() - centre) ** 2).sum(1)
    kth = np.sort(d)[6]
    assert (out == 0).sum() == (d < kth).sum() > 0
    assert set(torch.nonzero(out == 0).squeeze(1).tolist()) == set(np.nonzero(d < kth)[0].tolist())


def test_batch_equals_each_scene_alone(device):
    """Scenes of different sizes (one with fewer than k+1 locations), shuffled rows and head levels:
    the batched assignment is each scene's own assignment, with indices into the concatenated boxes."""
    rng = np.random.default_rng(1)
    sizes, n_boxes = (50, 5, 0, 80), (4, 2, 3, 0)
    scene = torch.tensor(rng.permutation(np.repeat(np.arange(4), sizes)), device=device)
    loc = torch.tensor(np.round(rng.uniform(0, 4, (len(scene), 3)) / 0.16) * 0.16, device=device)
    levels = torch.tensor(rng.integers(0, 2, len(scene)), device=device)
    boxes = [torch.tensor(rng.uniform(0, 4, (g, 6)), device=device) for g in n_boxes]
    box_levels = [torch.tensor(rng.integers(0, 2, g), device=device) for g in n_boxes]
    out = assign_boxes(loc, scene, levels, boxes, box_levels, k=6).cpu()
    first = np.cumsum((0,) + n_boxes)
    for b in range(4):
        rows = (scene == b).cpu()
        alone = assign_nearest(loc[rows.to(device)], boxes[b][:, :3], 6,
                               levels[rows.to(device)][:, None] == box_levels[b][None, :]).cpu()
        want = torch.where(alone >= 0, alone + int(first[b]), alone)
        assert out[rows].tolist() == want.tolist(), b
    assert (out >= 0).any()
