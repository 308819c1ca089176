"""The 2D colony detector: torchvision RetinaNet / Faster R-CNN trained, run and scored inside reeflift.

    models.py      ARCHS, ModelSpec, AnchorConfig, build_model (scratch and torchvision-pretrained layouts)
    pretrained.py  torchvision's COCO/ImageNet files from the torch hub cache (never downloaded), user files
    data.py        boxes by image (checked by core.io.coco), image loading at the model size, augmentation
    train.py       TrainConfig, train_detector (checkpoint per epoch, exact resume, progress/cancel,
                   fine-tuning freezes, AMP and batch size on CUDA, DataLoader workers)
    checkpoint.py  save/load checkpoints, load_detector, vocabulary checks, training_images, describe
    predict.py     predict_survey / predict_images -> Detections2D, write_detections
    importing.py   import_detections: COCO results made elsewhere, checked against the survey
    evaluate.py    mAP over IoU 0.2..0.8 and AP per class (core.evaluation.ap), report JSON/Markdown/PNG
    surveyview.py  load_survey(geometry=False) under the detector's names, split lookup

Submodules import torch; import them where needed (the API process never has to).
"""
import os as _os

# Before torch loads: OpenMP threads that spin-wait at every barrier make a shared CPU crawl (*measured*
# on the 2-core project machines under load ~6: 30 s vs 3 s a ResNet-18 RetinaNet training step). Passive
# waiting costs little on a dedicated machine. Set OMP_WAIT_POLICY yourself to override; no effect if
# torch was imported before this package.
_os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

