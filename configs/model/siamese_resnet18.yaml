# Siamese ResNet-18, torchvision, weights=None.
# Head: AdaptiveAvgPool(1) -> Flatten -> Linear(C, embedding_dim) -> Sigmoid; contrastive loss.
_target_: vloc_train.lit.siamese.SiameseModule
backbone: resnet18
embedding_dim: 1000
# euclidean (the paper) | l2_euclidean | cosine
distance: euclidean
margin: 1.0
# SGD as in the paper (lr 0.1); momentum and the cosine schedule are this project's choices.
lr: 0.1
momentum: 0.9
weight_decay: 0.0
nesterov: false
scheduler: cosine
warmup_epochs: 0
min_lr_ratio: 0.01
# Must match the datamodule's image size.
input_size: ${oc.select:data.image_size,224}
# per_image: each image standardised by its own channel mean/std (illumination invariance);
# fixed: (x - mean) / std with the values below. Applied inside the network (and the ONNX file).
input_norm: per_image
mean: null
std: null
# The validation threshold maximises: accuracy | f1 | youden
threshold_criterion: accuracy
# BatchNorm momentum for every BN layer (null: the backbone's own; 0.03 in the YOLO blocks).
bn_momentum: null
