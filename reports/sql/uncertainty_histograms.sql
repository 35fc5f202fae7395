-- Histograms of u and of the data entropy H (bits) per split: 10 equal bins on [0, 1], per label entry and per image.
WITH l AS (
    SELECT split, CAST(least(floor(u * 10), 9) AS INTEGER) AS ub,
           CAST(least(floor(entropy * 10), 9) AS INTEGER) AS hb, count(*) AS n
    FROM label_scores
    GROUP BY split, ub, hb
), i AS (
    SELECT split, CAST(least(floor(u_score * 10), 9) AS INTEGER) AS ub,
           CAST(least(floor(h_score * 10), 9) AS INTEGER) AS hb, count(*) AS n
    FROM image_scores
    GROUP BY split, ub, hb
), v AS (
    SELECT split, 'label' AS level, 'u' AS metric, ub AS bin, sum(n) AS n FROM l GROUP BY split, ub
    UNION ALL
    SELECT split, 'label', 'entropy', hb, sum(n) FROM l GROUP BY split, hb
    UNION ALL
    SELECT split, 'image', 'u_score', ub, sum(n) FROM i GROUP BY split, ub
    UNION ALL
    SELECT split, 'image', 'h_score', hb, sum(n) FROM i GROUP BY split, hb
)
SELECT split, level, metric, bin, round(bin / 10, 1) AS lo, round((bin + 1) / 10, 1) AS hi,
       CAST(n AS BIGINT) AS n,
       round(n / sum(n) OVER (PARTITION BY split, level, metric), 4) AS share
FROM v
ORDER BY CASE split WHEN 'train' THEN 0 WHEN 'val' THEN 1 WHEN 'test' THEN 2 ELSE 3 END,
         level DESC, metric, bin;
