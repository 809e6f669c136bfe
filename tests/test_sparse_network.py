"""A small TR3D-shaped network on kernels.sparse: stem conv k3 s2, max pool k2 s2, residual
stages with stride-2 1x1 downsample convs, a generative transposed neck with union-add, 1x1
heads and a BEV projection. Checks the coordinate sets level by level against python sets, the
union, gradients reaching every parameter, and that a second forward builds no kernel map."""
import pytest
import torch
from torch import nn

import kernels.sparse as sp


class Block(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        self.conv1 = sp.Conv3d(cin, cout, 3, stride)
        self.bn1 = sp.BatchNorm(cout)
        self.conv2 = sp.Conv3d(cout, cout, 3)
        self.bn2 = sp.BatchNorm(cout)
        self.relu = sp.ReLU()
        self.down = nn.Sequential(sp.Conv3d(cin, cout, 1, stride), sp.BatchNorm(cout)) \
            if stride != 1 or cin != cout else None

    def forward(self, x):
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + (self.down(x) if self.down is not None else x))


class TinyTR3D(nn.Module):
    def __init__(self, c=8):
        super().__init__()
        self.stem = nn.Sequential(sp.Conv3d(3, c, 3, 2), sp.BatchNorm(c), sp.ReLU(), sp.MaxPool3d(2, 2))
        self.stages = nn.ModuleList([nn.Sequential(Block(c, c, 2), Block(c, c, 1)) for _ in range(4)])
        self.up = nn.Sequential(sp.ConvTranspose3d(c, c, 3, 2, generative=True), sp.BatchNorm(c), sp.ReLU())
        self.lateral = nn.Sequential(sp.Conv3d(c, c, 3), sp.BatchNorm(c), sp.ReLU())
        self.head = sp.Conv3d(c, 4, 1, bias=True)

    def forward(self, x):
        levels = []
        x = self.stem(x)
        for stage in self.stages:
            x = stage(x)
            levels.append(x)
        top = self.up(levels[3])
        merged = self.lateral(levels[2] + top)
        return levels, top, merged, self.head(merged), merged.to_bev()


def down_set(coords, step):
    return {(r[0],) + tuple(v // step * step for v in r[1:]) for r in coords}


def test_tiny_tr3d_levels_union_and_cache(device):
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    pts = torch.rand(3000, 3, generator=gen) * torch.tensor([300.0, 250.0, 120.0])
    pts[:1500, 2] = 0  # a floor
    coords = torch.cat([torch.randint(0, 2, (3000, 1), generator=gen), pts.floor().long()], 1)
    coords = torch.unique(coords, dim=0).to(torch.int32)
    feats = torch.rand(coords.shape[0], 3, generator=gen)
    x = sp.SparseTensor(feats.to(device), coords.to(device))
    net = TinyTR3D().to(device)
    levels, top, merged, head, bev = net(x)
    rows = coords.tolist()
    assert [lv.stride for lv in levels] == [8, 16, 32, 64]
    for lv in levels:
        assert {tuple(r) for r in lv.coords.tolist()} == down_set(rows, lv.stride)
        assert len(lv) == len(down_set(rows, lv.stride))  # unique rows
    assert top.stride == 32
    top_set = {(r[0], r[1] + dx, r[2] + dy, r[3] + dz) for r in levels[3].coords.tolist()
               for dx in (-32, 0, 32) for dy in (-32, 0, 32) for dz in (-32, 0, 32)}
    assert {tuple(r) for r in top.coords.tolist()} == top_set
    l2_set = {tuple(r) for r in levels[2].coords.tolist()}
    assert {tuple(r) for r in merged.coords.tolist()} == l2_set | top_set
    assert head.feats.shape == (len(merged), 4) and head.coord_key == merged.coord_key
    assert bev.coords.shape[1] == 3 and bev.stride == 32
    assert {tuple(r) for r in bev.coords.tolist()} == {r[:3] for r in l2_set | top_set}
    (head.feats.square().sum() + bev.feats.sum()).backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    manager = x.manager
    misses = manager.misses
    net.eval()
    with torch.no_grad():
        again = net(x)[3]
    assert manager.misses == misses  # every map, downsampled set and union came from the cache
    assert again.coord_key == head.coord_key


def _random_norm(channels, gen):
    norm = sp.BatchNorm(channels)
    with torch.no_grad():
        norm.bn.weight.copy_(torch.rand(channels, generator=gen) + 0.5)
        norm.bn.bias.copy_(torch.randn(channels, generator=gen))
        norm.bn.running_mean.copy_(torch.randn(channels, generator=gen))
        norm.bn.running_var.copy_(torch.rand(channels, generator=gen) * 2 + 0.1)
    return norm


def test_conv_norm_folds_batchnorm_in_inference(device):
    """In eval mode without autograd, conv_norm runs one conv with the BatchNorm folded into its
    kernel and bias (the norm's module is not called) and equals norm(conv(x)); it refolds after
    the statistics change in place; in training mode or with autograd on it is norm(conv(x))."""
    gen = torch.Generator().manual_seed(1)
    coords = torch.unique(torch.cat([torch.zeros(800, 1, dtype=torch.long),
                                     torch.randint(0, 24, (800, 3), generator=gen)], 1), dim=0)
    x = sp.SparseTensor(torch.randn(len(coords), 6, generator=gen).to(device),
                        coords.to(torch.int32).to(device))
    convs = [sp.Conv3d(6, 5, 3), sp.Conv3d(6, 5, 3, stride=2, bias=True), sp.Conv3d(6, 5, 1),
             sp.ConvTranspose3d(6, 5, 3, 1, generative=True)]
    for conv in convs:
        norm = _random_norm(5, gen)
        if conv.bias is not None:
            torch.nn.init.normal_(conv.bias)
        conv, norm = conv.to(device), norm.to(device).eval()
        calls = []
        norm.bn.register_forward_hook(lambda *_: calls.append(1))
        with torch.no_grad():
            folded = sp.conv_norm(conv, norm, x)
            assert not calls  # the norm's own pass did not run
            reference = norm(conv(x))
            assert folded.coord_key == reference.coord_key
            torch.testing.assert_close(folded.feats, reference.feats, rtol=1e-5, atol=1e-5)
            norm.bn.running_var.mul_(4.0)  # in place: the cached fold must be rebuilt
            torch.testing.assert_close(sp.conv_norm(conv, norm, x).feats, norm(conv(x)).feats,
                                       rtol=1e-5, atol=1e-5)
        calls.clear()
        out = sp.conv_norm(conv, norm, x)  # eval with autograd: the norm runs, gradients reach it
        out.feats.sum().backward()
        assert calls and norm.bn.weight.grad is not None and conv.kernel.grad is not None
        norm.train()
        before = norm.bn.running_mean.clone()
        with torch.no_grad():
            sp.conv_norm(conv, norm, x)
        assert not torch.equal(before, norm.bn.running_mean)  # training mode: batch statistics
    with pytest.raises(TypeError, match="BatchNorm"):
        sp.conv_norm(convs[0], torch.nn.BatchNorm1d(5), x)


def test_folded_batchnorm_is_kept_in_the_autocast_dtype(device):
    """Under autocast the folded kernel and bias are cast to the compute dtype once and kept
    (no cast per call), and the conv computes exactly what it computes with the fp32 fold cast
    on the way in; outside autocast the fp32 fold comes back. bf16 is not folded (too coarse for
    the folded shift)."""
    dtype = torch.float16
    gen = torch.Generator().manual_seed(3)
    coords = torch.unique(torch.cat([torch.zeros(600, 1, dtype=torch.long),
                                     torch.randint(0, 16, (600, 3), generator=gen)], 1), dim=0)
    x = sp.SparseTensor(torch.randn(len(coords), 4, generator=gen).to(device),
                        coords.to(torch.int32).to(device))
    conv, norm = sp.Conv3d(4, 8, 3).to(device), _random_norm(8, gen).to(device).eval()
    with torch.no_grad():
        kernel32, bias32 = norm.folded(conv)
        with torch.autocast(device.type, dtype=dtype):
            out = sp.conv_norm(conv, norm, x, relu=True)
            kernel, bias = norm.folded(conv, dtype)
            assert kernel.dtype == bias.dtype == dtype
            assert norm.folded(conv, dtype)[0] is kernel  # kept, not cast again
            reference = conv.run(x, kernel32, bias32, relu=True)  # fp32 fold, cast in the conv
        assert out.feats.dtype == dtype
        assert torch.equal(out.feats, reference.feats)
        assert torch.equal(kernel, kernel32.to(dtype)) and torch.equal(bias, bias32.to(dtype))
        assert norm.folded(conv)[0].dtype == torch.float32
        assert norm.folded(conv, torch.bfloat16) is None


def test_conv_norm_module_state_dict_and_fold(device, monkeypatch):
    """ConvNorm keeps the nn.Sequential(conv, BatchNorm, ReLU) state dict, and its inference
    output equals that Sequential's."""
    gen = torch.Generator().manual_seed(2)
    torch.manual_seed(2)
    plain = nn.Sequential(sp.Conv3d(4, 8, 3), _random_norm(8, gen), sp.ReLU())
    block = sp.ConvNorm(sp.Conv3d(4, 8, 3))
    assert list(block.state_dict()) == list(plain.state_dict())
    block.load_state_dict(plain.state_dict())
    plain, block = plain.to(device).eval(), block.to(device).eval()
    coords = torch.unique(torch.cat([torch.zeros(500, 1, dtype=torch.long),
                                     torch.randint(0, 16, (500, 3), generator=gen)], 1), dim=0)
    x = sp.SparseTensor(torch.randn(len(coords), 4, generator=gen).to(device),
                        coords.to(torch.int32).to(device))
    with torch.no_grad():
        torch.testing.assert_close(block(x).feats, plain(x).feats, rtol=1e-5, atol=1e-5)
        assert block[1].folded(block[0]) is not None
        monkeypatch.setattr(sp.modules, "FOLD_BATCHNORM", False)
        assert block[1].folded(block[0]) is None  # the switch bench.model_speed --no-fold sets
        torch.testing.assert_close(block(x).feats, plain(x).feats, rtol=0, atol=0)
