-- Error rate against u per label and split: label entries in 10 equal u bins on [0, 1] (bin 0 = most certain).
WITH agg AS (
    SELECT split, label, CAST(least(floor(u * 10), 9) AS INTEGER) AS u_bin, count(*) AS n,
           avg(CASE WHEN correct THEN 0.0 ELSE 1.0 END) AS error_rate
    FROM label_scores
    GROUP BY split, label, u_bin
)
SELECT a.split, l.label_index, a.label, a.u_bin, round(a.u_bin / 10, 1) AS u_lo,
       round((a.u_bin + 1) / 10, 1) AS u_hi, a.n, round(a.error_rate, 4) AS error_rate
FROM agg a
JOIN labels l USING (label)
ORDER BY CASE a.split WHEN 'train' THEN 0 WHEN 'val' THEN 1 WHEN 'test' THEN 2 ELSE 3 END,
         l.label_index, a.u_bin;
