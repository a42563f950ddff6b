# expect: quality
quality: 5
