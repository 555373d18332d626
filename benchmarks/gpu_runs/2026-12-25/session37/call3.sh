# Call 3 (H100): issue 6's same-run pair.
bash benchmarks/gpu_suite.sh $OUT train_official ${1:-330}
