# Siamese YOLOv5s (seed 000): this project's CSPDarknet (512x7x7 at 224) + the paper's head.
# Head: AdaptiveAvgPool(1) -> Flatten -> Linear(C, embedding_dim) -> Sigmoid; contrastive loss.
_target_: vloc_train.lit.siamese.SiameseModule
# model.backbone is a spec the network builds itself, so Hydra passes it through unbuilt.
_recursive_: false
# The feature extractor's constructor (returns the module and its output channels); a new
# backbone is a constructor and a config file. A built-in name (model.backbone=yolov5) works too.
backbone:
  _target_: vloc_train.models.siamese.yolov5_backbone
embedding_dim: 1000
# euclidean (the paper) | l2_euclidean | cosine
distance: euclidean
# Contrastive margin. 1.0 lets 1000-d sigmoid embeddings collapse to one point in short runs
# (docs/siamese.md); 5.0 keeps different places apart. The paper does not give its margin.
margin: 5.0
# Plain SGD at lr 0.1 as in the paper (momentum 0 = torch.optim.SGD's default); the cosine
# schedule is this project's choice. Short CPU runs use lr 0.003 with momentum 0.9.
lr: 0.1
momentum: 0.0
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
# Head: pooling avg (the paper) | gem (generalised mean, p learnt); embedding_activation sigmoid (the paper)
# | none (a linear embedding: with l2_euclidean it spreads over the whole unit sphere).
pooling: avg
embedding_activation: sigmoid
mean: null
std: null
# The validation threshold maximises: accuracy | f1 | youden
threshold_criterion: accuracy
# BatchNorm momentum for every BN layer (null: the backbone's own; 0.03 in the YOLO blocks).
bn_momentum: null
