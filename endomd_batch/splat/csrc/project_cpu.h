// The fused CPU projection (project_cpu.cpp), registered by rasterize_cpu.cpp's module.
#pragma once

#include <torch/extension.h>

#include <vector>

// (index, means2d, conics, depths, log-opacities, colours, cut level, half extents) of the
// Gaussians that can contribute to the image. consts: fx, fy, cx, cy, width, height, near, far,
// low-pass, log alpha_min, cutoff², and the four limits of x/z and y/z.
std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor log_scales, at::Tensor quats,
                                        at::Tensor logits, at::Tensor colors, at::Tensor w2c,
                                        std::vector<double> consts);

// Gradients w.r.t. means, log-scales, quats (empty when isotropic), opacity logits, colours and
// the 4x4 world_to_camera, from those of the forward's differentiable outputs.
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor log_scales,
                                         at::Tensor quats, at::Tensor logits, at::Tensor colors,
                                         at::Tensor w2c, std::vector<double> consts,
                                         at::Tensor index, at::Tensor g_means2d,
                                         at::Tensor g_conics, at::Tensor g_depths,
                                         at::Tensor g_logo, at::Tensor g_colors);
